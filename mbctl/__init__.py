"""mbctl: tip-tracking control of underactuated multibody chains.

Imports are lazy: ``import mbctl`` is cheap, and the heavy stack (Pinocchio, ProxSuite,
Rerun) is loaded by the module that needs it.
"""

from __future__ import annotations

import os as _os
import sys as _sys

# mbctl's matrices are small (a few states, horizons of ~100): a multi-threaded BLAS only
# adds thread wake-ups and, on a machine with few cores, threads spinning against the
# loop (an 18-state eig + Lyapunov solve took 12 ms with OpenBLAS's thread pool, 0.6 ms
# without; results are bit-identical). So BLAS runs single-threaded, unless the
# environment says otherwise (OPENBLAS_NUM_THREADS, or MBCTL_BLAS_THREADS for mbctl
# alone). This only takes effect when numpy is not yet imported; Dask workers inherit it.
if "numpy" not in _sys.modules:
    _os.environ.setdefault("OPENBLAS_NUM_THREADS", _os.environ.get("MBCTL_BLAS_THREADS", "1"))

__version__ = "0.1.0"

__all__ = ["__version__"]
