"""Where a robot's files come from: a URDF path, or a robot shipped by the
``example-robot-data`` wheel (``example-robot-data:<dir>/urdf/<file>.urdf``), its default
sidecar path, and the capture of urdfdom's C-level error output while parsing.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
from pathlib import Path

from mbctl.errors import RobotError
from mbctl.rundir import is_inside


EXAMPLE_ROBOT_DATA_PREFIX = "example-robot-data:"


def example_robot_data_dir() -> Path:
    """Where the ``example-robot-data`` wheel installs its robots."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:  # pragma: no cover
        raise RobotError("example-robot-data is not installed") from None
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():  # pragma: no cover
        raise RobotError(f"example-robot-data has no robots folder at {root}")
    return root


def resolve_urdf(spec: str | Path) -> Path:
    """A URDF path, or ``example-robot-data:<dir>/urdf/<file>.urdf`` for the shipped robots."""
    text = str(spec)
    if text.startswith(EXAMPLE_ROBOT_DATA_PREFIX):
        rel = text[len(EXAMPLE_ROBOT_DATA_PREFIX):]
        root = example_robot_data_dir()
        path = root / rel
        # a name inside the package: relative, no '..', and (links followed) under its robots/
        if not rel or Path(rel).is_absolute() or ".." in Path(rel).parts or "\0" in rel:
            raise RobotError(
                f"{text}: expected a path inside example-robot-data's robots/ folder (relative, without "
                "'..'), e.g. example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf"
            )
        if path.exists() and not is_inside(path, root):
            raise RobotError(f"{text}: links outside example-robot-data's robots/ folder")
        if not path.is_file():
            raise RobotError(
                f"{text}: no such file in example-robot-data (looked at {path}); "
                "give the path relative to its robots/ folder, e.g. "
                "example-robot-data:double_pendulum_description/urdf/double_pendulum.urdf"
            )
        return path
    path = Path(text)
    if not path.is_file():
        raise RobotError(f"{path}: URDF file not found")
    return path


def default_sidecar_path(urdf: Path, spec: str | Path | None = None) -> Path:
    """``arm.urdf`` -> ``arm.toml`` beside it. For ``example-robot-data:...`` URDFs, which
    live in the installed package, the sidecar is ``robots/<name>.toml`` under the
    current directory."""
    if spec is not None and str(spec).startswith(EXAMPLE_ROBOT_DATA_PREFIX):
        return Path("robots") / f"{urdf.stem}.toml"
    return urdf.with_suffix(".toml")


def is_sdf(path: Path, text: str | None = None) -> bool:
    """An SDFormat file: named ``.sdf``, or its root element is ``<sdf>``."""
    if Path(path).suffix.lower() == ".sdf":
        return True
    if text is None:
        try:
            with open(path, "rb") as f:
                text = f.read(4096).decode("utf-8", "replace")
        except OSError:
            return False
    head = re.sub(r"<\?.*?\?>|<!--.*?-->", "", text[:4096], flags=re.S).lstrip()
    return head.startswith("<sdf")


def urdf_error(path: Path, captured: str, exc: BaseException | None = None) -> str:
    """One line for a URDF that urdfdom (Pinocchio's parser) rejects: urdfdom's own reason,
    read from what it printed on stderr, and what to do about it."""
    reasons = [line.split("Error:", 1)[1].strip() for line in captured.splitlines() if "Error:" in line]
    reasons = [r for r in reasons if r]
    if not reasons:
        first = str(exc).strip().splitlines()[0] if exc is not None and str(exc).strip() else type(exc).__name__
        return f"{path}: not a valid URDF ({first})"
    reason = reasons[0]
    xml = re.search(r"XML_ERROR_(\w+).*?Line number=(\d+)", reason)
    if xml:
        return (f"{path}: not a valid URDF: not well-formed XML near line {xml.group(2)} (urdfdom: "
                f"XML_ERROR_{xml.group(1)}; an element left open is reported where it opens); fix the XML")
    todo = "fix the URDF there (urdfdom's check_urdf shows the same)"
    if "Could not find the 'robot' element" in reason:
        todo = "a URDF's root element is <robot name=\"...\">"
    elif "To fix this problem" in reason:  # urdfdom says what to do itself (a missing parent link)
        todo = ""
    elif m := re.search(r"child link \[(.+?)\] of joint \[(.+?)\] not found", reason):
        todo = f"add <link name=\"{m.group(1)}\"/>, or make the <child> of joint {m.group(2)} a link that exists"
    elif "has no known type" in reason:
        todo = "a joint's type is revolute, prismatic, continuous or fixed"
    elif "is not unique" in reason:
        todo = "give each link and joint its own name"
    return f"{path}: not a valid URDF: {reason.rstrip('.')}" + (f"; {todo}" if todo else "")


@contextlib.contextmanager
def _quiet_stderr():
    """urdfdom prints parse errors on the C stderr; we report them ourselves, in one line.
    Yields a list that receives the captured text when the block ends."""
    import tempfile

    captured: list[str] = []
    fd = 2  # urdfdom writes to the C library's stderr, whatever sys.stderr is
    try:
        sys.stderr.flush()
        saved = os.dup(fd)
    except (AttributeError, ValueError, OSError):  # pragma: no cover - no fd 2
        yield captured
        return
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), fd)
        try:
            yield captured
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            sink.seek(0)
            captured.append(sink.read(65536).decode("utf-8", "replace"))
