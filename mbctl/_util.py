"""Small helpers shared across mbctl: atomic file writes and value checks."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` then rename, so no half-written file is ever left
    under ``path``; the temporary is removed on failure. The file gets the usual
    permissions (0666 less the umask), not mkstemp's 0600."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def is_number(value) -> bool:
    """An int or a float, not a bool (TOML gives all three)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_number_list(value) -> bool:
    return isinstance(value, list) and all(is_number(v) for v in value)
