"""One module per benchmark section; each ``bench_*`` returns {"figures": ..., "details": ...}."""
