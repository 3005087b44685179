"""Small helpers shared across mbctl: atomic file writes and value checks."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib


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


def read_toml(path: Path, error: type[Exception], what: str, text: str | None = None) -> dict:
    """Parse the TOML file ``path`` (or ``text``, its contents read elsewhere); any failure
    is one ``error`` that names the file."""
    try:
        return tomllib.loads(Path(path).read_text() if text is None else text)
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def registrar(table: dict, what: str, attribute: str):
    """A decorator factory that files a class under a name in ``table`` and sets
    ``cls.<attribute> = name``; a name registered twice is an error."""
    from mbctl.errors import RegistryError

    def register(name: str):
        def deco(cls):
            if name in table:
                raise RegistryError(f"{what} {name!r} is registered twice")
            setattr(cls, attribute, name)
            table[name] = cls
            return cls

        return deco

    return register
