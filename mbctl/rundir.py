"""Run directories that are never half-written, never lost and never shared.

Every command that writes results (``study``, ``sweep``, ``tune``, ``report``) writes them
through :class:`RunDirectory`, with the same rules:

- a directory is used only if it is new, empty, or a run of the same kind (``RUN_KINDS``:
  a study's ``summary.json``, a sweep's ``sweep.json``, a tune's ``tune.json``, and only
  the files that kind writes); anything else, another kind's run included, is refused
  before anything is written;
- a command writes into a sibling temporary directory (``runs/.<name>.tmp-XXXX``) and swaps
  it in place of ``runs/<name>`` only when every file is written, with one
  ``renameat2(RENAME_EXCHANGE)`` on Linux (two renames elsewhere); the earlier result is
  deleted only after it. So a command that fails (bad input, an exception, a full disk)
  leaves the earlier result whole and nothing of its own;
- a lock (``fcntl.flock`` on ``runs/.<name>.lock``, kept beside the directory) refuses a
  second command writing the same directory; the kernel releases it when the process
  ends, however it ends;
- what an interrupted or faulted command had finished (a study's finished controllers, a
  sweep's finished cases) is kept, marked unfinished (``"complete": false`` in the kind's
  marker): in ``runs/<name>`` when that holds no finished result, else in
  ``runs/<name>.partial`` (:meth:`RunDirectory.keep_partial`). A command killed outright
  leaves its temporary directory; the next command of that name keeps its finished part
  the same way and removes the rest, so no temporary directory outlives the next start.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mbctl.errors import MbctlError


class RunDirectoryError(MbctlError):
    """A run directory cannot be used: it is a file, read-only, locked, or not a run."""


@dataclass(frozen=True)
class RunKind:
    """What one command writes into its directory.

    marker: the JSON file that makes a directory a run of this kind (it may say
        ``"complete": false`` for a partial result). names, suffixes: every file it may
        write. legacy: the header of a CSV file that marks a run of an older mbctl,
        written before the marker existed (file name, first characters)."""

    name: str
    marker: str
    names: tuple = ()
    suffixes: tuple = ()
    legacy: tuple | None = None

    def owns(self, filename: str) -> bool:
        if filename in self.names or (self.suffixes and filename.endswith(self.suffixes)):
            return True
        return filename.startswith(".") and filename.endswith((".part", ".part.png"))  # a write under way


RUN_KINDS = {
    "study": RunKind("study", "summary.json", suffixes=(".npz", ".rrd", ".png", ".json", ".toml", ".md", ".part")),
    "sweep": RunKind("sweep", "sweep.json", names=("sweep.json", "sweep.csv", "sweep.png"),
                     legacy=("sweep.csv", "case,")),
    "tune": RunKind("tune", "tune.json", names=("tune.json", "candidates.csv", "pareto.png", "tuned.toml"),
                    legacy=("candidates.csv", "id,source,")),
}
# What mbctl writes into a study's run directory; anything else is the user's.
RUN_SUFFIXES = RUN_KINDS["study"].suffixes
KERNEL_FILE_SYSTEMS = ("/proc", "/sys", "/dev")
PARTIAL_SUFFIX = ".partial"


def check_name_text(name: str, what: str) -> None:
    """A name that names a file or directory, and is printed in messages: printable (no
    newline, no terminal escape)."""
    if not name.isprintable():
        raise RunDirectoryError(f"{what} = {name!r} has a control character (a newline, a tab, an escape); "
                                "expected a printable name on one line")


def check_encodable(path: Path, shown) -> None:
    """A path this locale can name: with a C/POSIX locale (ASCII file names) a non-ASCII
    name cannot be created."""
    import sys

    try:
        os.fsencode(path)
    except UnicodeEncodeError:
        raise RunDirectoryError(
            f"{ascii(str(shown))}: cannot be a file name with this locale's {sys.getfilesystemencoding()} file "
            "names; use a UTF-8 locale (LC_ALL=C.UTF-8) or PYTHONUTF8=1, or an ASCII name"
        ) from None


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def is_inside(path: Path, root: Path) -> bool:
    """``path`` (symlinks followed) lies inside ``root``."""
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except (ValueError, OSError, RuntimeError):
        return False


def read_marker(directory: Path, kind: RunKind) -> dict | None:
    """The parsed marker of a ``kind`` run in ``directory`` (a legacy run: {}), or None."""
    marker = Path(directory) / kind.marker
    try:
        if marker.is_file() and not marker.is_symlink():
            data = json.loads(marker.read_text())
            return data if isinstance(data, dict) else {}
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    if kind.legacy is not None:
        fname, head = kind.legacy
        try:
            with open(Path(directory) / fname, encoding="utf-8") as fh:
                if fh.read(len(head)) == head:
                    return {}
        except (OSError, UnicodeDecodeError):
            pass
    return None


def is_finished(directory: Path, kind: RunKind) -> bool:
    """``directory`` holds a finished run of ``kind`` (not a partial one)."""
    marker = read_marker(directory, kind)
    return marker is not None and marker.get("complete", True) is not False


def kind_of(directory: Path) -> str | None:
    """Which kind of run ``directory`` holds, by its marker (None: none)."""
    for name, kind in RUN_KINDS.items():
        if (Path(directory) / kind.marker).is_file():
            return name
    return None


class RunDirectory:
    """``with RunDirectory(path, kind) as rd: ...write into rd.staging...; rd.commit()``.

    ``check()`` validates the path without touching the file system; ``open()`` creates
    the parent, takes the lock and makes the staging directory (``open(copy=True)``: a
    copy of the current run, hard links where it can, for a command that adds to a run,
    as ``report`` does); ``commit()`` swaps it in; leaving the block without a commit
    removes the staging directory and frees the lock. ``keep_partial()`` keeps an
    unfinished result instead (see the module docstring).
    """

    def __init__(self, path: Path, kind: str = "study"):
        path = Path(path)
        self.shown = path  # as the user gave it, for messages
        absolute = Path(os.path.abspath(path))  # '..' folded, the last symlink not followed
        if absolute.name in ("", ".", ".."):
            raise RunDirectoryError(f"{path}: not usable as a run directory; give a directory name")
        check_encodable(absolute, path)
        self.kind = RUN_KINDS[kind]
        self.path = absolute
        self.parent = absolute.parent
        self.name = absolute.name
        self.lock_path = self.parent / f".{self.name}.lock"
        self.staging: Path | None = None
        self._lock_fd: int | None = None
        self.committed = False
        self.had_run = False
        self.kept: Path | None = None  # where keep_partial() put an unfinished result

    @property
    def partial_path(self) -> Path:
        """Where an unfinished result goes when the directory holds a finished one."""
        return self.parent / f"{self.name}{PARTIAL_SUFFIX}"

    # ------------------------------------------------------------------ checks
    def check(self) -> None:
        """Every check that needs no write: kernel file systems, files in the way, and an
        existing directory that is not a run of this kind."""
        text = str(self.path)
        for root in KERNEL_FILE_SYSTEMS:
            if text == root or text.startswith(root + "/"):
                raise RunDirectoryError(f"{self.shown}: lies under {root}, a kernel file system; "
                                        "choose another --out")
        if self.path.is_symlink():  # a run replaces its directory as a whole: it would replace the link
            raise RunDirectoryError(self._link_refusal())
        if self.path.exists() and not self.path.is_dir():
            raise RunDirectoryError(f"{self.shown}: exists and is a file; expected a directory for the run")
        for ancestor in self.path.parents:
            try:
                ancestor.stat()
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    raise RunDirectoryError(f"{self.shown}: {ancestor} is a symbolic link loop") from None
                continue
            if not ancestor.is_dir():
                raise RunDirectoryError(f"{self.shown}: lies under {ancestor}, which is a file")
            break
        if self.path.is_dir() and not self.path.is_symlink():
            check_kind(self.path, self.kind, self.shown)
            self.had_run = is_finished(self.path, self.kind)

    def _link_refusal(self) -> str:
        try:
            target = os.readlink(self.path)
        except OSError:
            target = "?"
        points = (f"to {target}, which does not exist" if not os.path.exists(self.path)
                  else f"to {target}, a directory: give that directory" if os.path.isdir(self.path)
                  else f"to {target}, a file")
        return (f"{self.shown}: is a symbolic link ({points}); a run replaces its directory as a whole, "
                "which would replace the link: choose a directory")

    def check_existing(self) -> None:
        """For a command that adds to a run (report): the directory must be a finished
        run of this kind."""
        if self.path.is_symlink():
            raise RunDirectoryError(self._link_refusal())
        if not self.path.is_dir():
            raise RunDirectoryError(f"{self.shown}: not a finished {self.kind.name} run directory "
                                    "(no such directory)")
        self.check()

    # ------------------------------------------------------------------ lifecycle
    def open(self, copy: bool = False) -> Path:
        """Create the parent, take the lock, clear stale staging, make the staging dir
        (with ``copy``: holding the current run's files)."""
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
        for stale in sorted(self.parent.glob(f".{self.name}.tmp-*")):  # left by a killed run
            marker = read_marker(stale, self.kind) if stale.is_dir() and not stale.is_symlink() else None
            if marker is not None and marker.get("complete", True) is False and marker.get("cases_done", 1):
                self.staging = stale
                self.keep_partial()  # its finished part, as an interrupt would have kept it
                self.staging = None
            _remove(stale)
        try:
            self.staging = Path(tempfile.mkdtemp(prefix=f".{self.name}.tmp-", dir=self.parent))
            os.chmod(self.staging, 0o777 & ~_umask())
            if copy and self.path.is_dir():
                for entry in os.scandir(self.path):
                    if entry.is_file(follow_symlinks=False):
                        _link_or_copy(Path(entry.path), self.staging / entry.name,
                                      link=entry.name.endswith(LINKED_SUFFIXES))
        except OSError as exc:
            self.close()
            raise RunDirectoryError(f"{self.shown}: cannot create the run directory ({_why(exc)})") from None
        return self.staging

    def commit(self) -> None:
        """Swap the staging directory in; the earlier run (if any) is removed after."""
        if self.staging is None:
            raise RunDirectoryError(f"{self.shown}: nothing to put in place (the run directory was never opened)")
        self._swap_in(self.staging, self.path)
        self.committed = True  # self.staging now holds the earlier run (or nothing): removed by close()

    def _swap_in(self, staging: Path, target: Path) -> None:
        try:
            if os.path.lexists(target):
                if not _exchange(staging, target):
                    old = Path(tempfile.mkdtemp(prefix=f".{self.name}.tmp-", dir=self.parent))
                    os.replace(target, old / "old")
                    os.replace(staging, target)
                    self.staging = old
                    return
                self.staging = staging  # now the earlier run
            else:
                os.rename(staging, target)
                self.staging = None
        except OSError as exc:
            raise RunDirectoryError(f"{self.shown}: cannot put the finished run in place ({_why(exc)})") from None

    def keep_partial(self) -> Path | None:
        """Keep the staging directory, which holds an unfinished result marked
        ``"complete": false``: in the run directory when it holds no finished result,
        else in ``<name>.partial`` (replacing an earlier partial result there). Returns
        where it went, or None when it could not be kept (the staging is then removed)."""
        import fcntl

        if self.staging is None or self._lock_fd is None:
            return None
        marker = read_marker(self.staging, self.kind)
        if marker is None or marker.get("complete", True) is not False:
            return None  # no marker yet (interrupted while writing it): nothing whole to keep
        target = self.path
        if os.path.lexists(target):
            try:
                check_kind(target, self.kind, self.shown) if target.is_dir() and not target.is_symlink() else None
                finished = is_finished(target, self.kind)
            except RunDirectoryError:
                finished = True  # not ours to replace
            if finished:
                target = self.partial_path
        fd = None
        try:
            if target != self.path:
                if os.path.lexists(target):
                    if not target.is_dir() or target.is_symlink() or is_finished(target, self.kind):
                        return None  # not an earlier partial result: left alone
                    check_kind(target, self.kind, target)
                fd = os.open(self.parent / f".{target.name}.lock", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._swap_in(self.staging, target)
        except (OSError, RunDirectoryError):
            return None
        finally:
            if fd is not None:
                os.close(fd)
        self.kept = target
        return target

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


class RunInterrupted(KeyboardInterrupt):
    """A Ctrl-C that reached a command writing a run directory; ``message`` says what is
    unfinished and where the finished part was kept (the CLI prints it)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


def keep_message(rundir: RunDirectory, done: str | None, short: bool = False) -> str:
    """Keep an unfinished command's finished part (``done``, e.g. "1 finished controller
    (std)"; None: nothing to keep) with :meth:`RunDirectory.keep_partial`, and say where.
    short: only "kept in <where>" (empty when nothing was kept)."""
    kept = rundir.keep_partial() if done and rundir.staging is not None else None
    shown = None if kept is None else (rundir.shown if kept == rundir.path else rundir.shown.parent / kept.name)
    if short:
        return f"kept in {shown} (marked unfinished)" if shown is not None else ""
    if kept == rundir.path:
        return f"{rundir.shown} is unfinished: {done}, kept there, marked unfinished"
    if shown is not None:
        return f"{rundir.shown} is unchanged; {done}, kept in {shown}, marked unfinished"
    return f"{rundir.shown} is unfinished; nothing in it was changed"


def interrupted(rundir: RunDirectory, finished: list[str], what: str) -> RunInterrupted:
    """The interrupt of a command that had finished ``finished`` (names of ``what``s)."""
    done = None
    if finished:
        done = f"{len(finished)} finished {what}{'s' if len(finished) > 1 else ''} ({', '.join(finished)})"
    return RunInterrupted(keep_message(rundir, done))


def check_kind(path: Path, kind: RunKind, shown) -> None:
    """An existing directory may be written as a ``kind`` run only if it is empty or a
    run of that kind holding only that kind's files."""
    try:
        entries = list(os.scandir(path))
    except OSError as exc:
        raise RunDirectoryError(f"{shown}: cannot read it ({_why(exc)})") from None
    if not entries:
        return
    names = {e.name for e in entries}
    for other in RUN_KINDS.values():
        if other is not kind and other.marker in names and kind.marker not in names:
            raise RunDirectoryError(
                f"{shown}: holds a {other.name} run ({other.marker}); a {kind.name} writes a directory "
                f"of its own: choose another --out"
            )
    foreign = sorted(e.name for e in entries
                     if not (e.is_file(follow_symlinks=False) or e.is_symlink()) or not kind.owns(e.name))
    if foreign:
        raise RunDirectoryError(
            f"{shown}: exists and is not a run directory (it holds {foreign[0]!r}); a {kind.name} "
            "replaces its directory as a whole: choose a new or empty directory with --out"
        )
    if read_marker(path, kind) is None:
        raise RunDirectoryError(
            f"{shown}: exists and is not a {kind.name} run directory (it has no {kind.marker}); a "
            f"{kind.name} replaces its directory as a whole: choose a new or empty directory with --out"
        )


# The time series and recordings that a command adding to a run (report) never writes:
# hard-linked into its staging copy (no space, no time); every other file is copied, so a
# writer that writes in place cannot reach the run through a shared inode.
LINKED_SUFFIXES = (".npz", ".rrd")


def _link_or_copy(src: Path, dst: Path, link: bool) -> None:
    if link:
        try:
            os.link(src, dst, follow_symlinks=False)
            return
        except OSError:
            pass
    shutil.copy2(src, dst, follow_symlinks=False)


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
