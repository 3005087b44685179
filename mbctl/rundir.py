"""Run directories that are never half-written, never lost and never shared.

A study writes into a sibling temporary directory (``runs/.<name>.tmp-XXXX``) and swaps it
in place of ``runs/<name>`` only when every file is written. So

- a run that fails (bad input, an exception, a full disk) or is interrupted leaves an
  earlier finished run in ``runs/<name>`` exactly as it was;
- the swap is one ``renameat2(RENAME_EXCHANGE)`` on Linux (two renames elsewhere), and
  the earlier run is deleted only after it;
- a lock (``fcntl.flock`` on ``runs/.<name>.lock``, kept beside the directory) refuses a
  second run into the same directory while one is running; the kernel releases it when
  the process ends, however it ends;
- a temporary directory left by a killed run is removed by the next run of that name.

An existing directory is replaced only if it looks like a run directory (it holds only the
files mbctl writes), so ``--out`` can never wipe a directory of other files.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

from mbctl.errors import MbctlError


class RunDirectoryError(MbctlError):
    """A run directory cannot be used: it is a file, read-only, locked, or not a run."""


# What mbctl writes into a run directory (study, report); anything else is the user's.
RUN_SUFFIXES = (".npz", ".rrd", ".png", ".json", ".toml", ".md", ".part")
KERNEL_FILE_SYSTEMS = ("/proc", "/sys", "/dev")


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def is_inside(path: Path, root: Path) -> bool:
    """``path`` (symlinks followed) lies inside ``root``."""
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except (ValueError, OSError, RuntimeError):
        return False


class RunDirectory:
    """``with RunDirectory(path) as rd: ...write into rd.staging...; rd.commit()``.

    ``check()`` validates the path without touching the file system; ``open()`` creates
    the parent, takes the lock and makes the staging directory; ``commit()`` swaps it in;
    leaving the block without a commit removes the staging directory and frees the lock.
    """

    def __init__(self, path: Path):
        path = Path(path)
        self.shown = path  # as the user gave it, for messages
        absolute = Path(os.path.abspath(path))  # '..' folded, the last symlink not followed
        if absolute.name in ("", ".", ".."):
            raise RunDirectoryError(f"{path}: not usable as a run directory; give a directory name")
        self.path = absolute
        self.parent = absolute.parent
        self.name = absolute.name
        self.lock_path = self.parent / f".{self.name}.lock"
        self.staging: Path | None = None
        self._lock_fd: int | None = None
        self.committed = False
        self.had_run = False

    # ------------------------------------------------------------------ checks
    def check(self) -> None:
        """Every check that needs no write: kernel file systems, files in the way, and an
        existing directory that is not a run directory."""
        text = str(self.path)
        for root in KERNEL_FILE_SYSTEMS:
            if text == root or text.startswith(root + "/"):
                raise RunDirectoryError(f"{self.shown}: lies under {root}, a kernel file system; "
                                        "choose another --out")
        if self.path.is_symlink() and not self.path.is_dir():
            pass  # a dangling or file symlink: replaced, never followed
        elif self.path.exists() and not self.path.is_dir():
            raise RunDirectoryError(f"{self.shown}: exists and is a file; expected a directory for the run")
        for ancestor in self.path.parents:
            if ancestor.exists():
                if not ancestor.is_dir():
                    raise RunDirectoryError(f"{self.shown}: lies under {ancestor}, which is a file")
                break
        if self.path.is_dir() and not self.path.is_symlink():
            try:
                entries = list(os.scandir(self.path))
            except OSError as exc:
                raise RunDirectoryError(f"{self.shown}: cannot read it ({_why(exc)})") from None
            foreign = [e.name for e in entries
                       if not (e.is_file(follow_symlinks=False) or e.is_symlink())
                       or not e.name.endswith(RUN_SUFFIXES)]
            if foreign:
                raise RunDirectoryError(
                    f"{self.shown}: exists and is not a run directory (it holds {foreign[0]!r}); a run "
                    "replaces its directory as a whole: choose a new or empty directory with --out"
                )
            self.had_run = (self.path / "summary.json").is_file()

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Path:
        """Create the parent, take the lock, clear stale staging, make the staging dir."""
        import fcntl

        try:
            self.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            raise RunDirectoryError(f"{self.shown}: cannot create the run directory ({_why(exc)})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunDirectoryError(
                    f"{self.shown}: another mbctl run is writing this directory (lock {self.lock_path}); "
                    "wait for it to finish or choose another --out"
                ) from None
            raise RunDirectoryError(f"{self.shown}: cannot lock the run directory ({_why(exc)})") from None
        self._lock_fd = fd
        for stale in self.parent.glob(f".{self.name}.tmp-*"):  # left by a killed run
            _remove(stale)
        try:
            self.staging = Path(tempfile.mkdtemp(prefix=f".{self.name}.tmp-", dir=self.parent))
            os.chmod(self.staging, 0o777 & ~_umask())
        except OSError as exc:
            self.close()
            raise RunDirectoryError(f"{self.shown}: cannot create the run directory ({_why(exc)})") from None
        return self.staging

    def commit(self) -> None:
        """Swap the staging directory in; the earlier run (if any) is removed after."""
        assert self.staging is not None
        try:
            if os.path.lexists(self.path):
                if not _exchange(self.staging, self.path):
                    old = Path(tempfile.mkdtemp(prefix=f".{self.name}.tmp-", dir=self.parent))
                    os.replace(self.path, old / "old")
                    os.replace(self.staging, self.path)
                    self.staging = old
                    self.committed = True
                    return
            else:
                os.rename(self.staging, self.path)
                self.staging = None
        except OSError as exc:
            raise RunDirectoryError(f"{self.shown}: cannot put the finished run in place ({_why(exc)})") from None
        self.committed = True  # self.staging now holds the earlier run: removed by close()

    def close(self) -> None:
        if self.staging is not None:
            _remove(self.staging)
            self.staging = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _remove(path: Path) -> None:
    """Remove a directory tree or a link (never following it); errors are ignored: a
    leftover temporary is removed by the next run."""
    try:
        if path.is_symlink() or not path.is_dir():
            path.unlink(missing_ok=True)
        else:
            shutil.rmtree(path, ignore_errors=True)
    except OSError:
        pass


def _exchange(a: Path, b: Path) -> bool:
    """Atomically exchange two paths (Linux renameat2 RENAME_EXCHANGE); False when the
    system or the file system cannot."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))
