"""Small helpers shared across mbctl: atomic file writes and value checks."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from mbctl.errors import RegistryError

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
        return tomllib.loads(Path(path).read_text(encoding="utf-8") if text is None else text)  # TOML is UTF-8
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


_ENTRY_POINTS: dict | None = None


def entry_points(group: str) -> list:
    """The installed entry points of ``group``, read once per process for every mbctl
    group at once: a plugin is found in any process of the same environment, a Dask
    worker included.

    The metadata directories on sys.path are listed with os.scandir and only the
    entry_points.txt files that name an mbctl group are parsed (by importlib.metadata):
    importing importlib.metadata and walking its ~170 distributions costs 20-30 ms of
    every command here, for no plugin. As importlib.metadata.entry_points() does, a
    distribution counts once, its first directory on sys.path winning."""
    global _ENTRY_POINTS
    if _ENTRY_POINTS is None:
        found: dict = {}
        seen = set()
        for entry in sys.path:
            try:
                names = sorted(d.name for d in os.scandir(entry or ".") if d.name.endswith((".dist-info", ".egg-info")))
            except OSError:  # not a directory (a zip, a missing path)
                continue
            for dirname in names:
                name = dirname.rsplit(".", 1)[0].split("-", 1)[0].lower().replace("-", "_").replace(".", "_")
                if name in seen:
                    continue
                seen.add(name)
                path = os.path.join(entry or ".", dirname)
                try:
                    with open(os.path.join(path, "entry_points.txt"), encoding="utf-8") as fh:
                        text = fh.read()
                except OSError:
                    continue
                if "[mbctl." not in text:
                    continue
                from importlib.metadata import PathDistribution
                from pathlib import Path

                for ep in PathDistribution(Path(path)).entry_points:
                    if ep.group.startswith("mbctl."):
                        found.setdefault(ep.group, []).append(ep)
        _ENTRY_POINTS = found
    return list(_ENTRY_POINTS.get(group, []))


class Registry:
    """Named parts of one kind (controllers, reference models, trajectory kinds): the
    built-in ones, and those of installed plugins, found through the entry-point group
    ``group``.

    A plugin's distribution declares, in its pyproject.toml::

        [project.entry-points."mbctl.controllers"]
        lqr = "mbctl_lqr"            # a module whose import registers "lqr", or
        lqr = "mbctl_lqr:build"      # the object itself, registered under the entry's name

    ``register(name)`` is the decorator; a name registered twice is an error. An entry
    point that fails to load (a plugin uninstalled from under its metadata, say) does not
    stop the others: it is reported once on stderr, and asking for its name is the error
    that names the plugin (``unknown``). ``wrap(name, obj)`` turns a bare loaded object
    into the table's value (e.g. a factory into a controller entry).
    """

    def __init__(self, what: str, group: str, *, attribute: str | None = None, builtins=None, wrap=None):
        self.what, self.group, self.attribute = what, group, attribute
        self.table: dict = {}
        self._builtins = builtins  # a callable that imports the built-in parts
        self._wrap = wrap
        self._discovered = False
        self.broken: dict = {}  # entry-point name -> why it failed to load
        self.origin: dict = {}  # name -> the plugin entry point that registered it
        self._loading = None  # the entry point being loaded (its registrations are its)

    def add(self, name: str, value) -> None:
        if name in self.table:
            raise RegistryError(f"{self.what} {name!r} is registered twice")
        self.table[name] = value
        if self._loading is not None:
            self.origin[name] = f"{self._loading.name} = {self._loading.value!r}"

    def register(self, name: str):
        def deco(obj):
            if self.attribute is not None:
                setattr(obj, self.attribute, name)
            self.add(name, obj)
            return obj

        return deco

    def discover(self) -> None:
        """Import the built-in parts and load every plugin entry point (once)."""
        if self._discovered:
            return
        self._discovered = True
        if self._builtins is not None:
            self._builtins()
        for ep in entry_points(self.group):
            before = dict(self.table)
            self._loading = ep
            try:
                obj = ep.load()
                if ep.name in self.table or not ep.attr:
                    continue  # the module registered it on import
                value = self._wrap(ep.name, obj) if self._wrap is not None else obj
                if self.attribute is not None and not self._wrap:
                    setattr(value, self.attribute, ep.name)
                self.add(ep.name, value)
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001 - a plugin that raises, exits or names a
                # non-callable names itself, is skipped, and the others still work (SystemExit too)
                kind = "exited" if isinstance(exc, SystemExit) else "failed to load"
                detail = f"sys.exit({exc.code!r})" if isinstance(exc, SystemExit) else f"{type(exc).__name__}: {exc}"
                why = f"plugin entry point {ep.name} = {ep.value!r} (group {self.group}) {kind}: {detail}"
                self.broken[ep.name] = " ".join(why.split())
                for name in set(self.table) - set(before):  # half-registered: nothing of it is kept
                    self.table.pop(name, None)
                    self.origin.pop(name, None)
                import sys

                sys.stderr.write(f"mbctl: warning: {self.broken[ep.name]}; it is skipped\n")
                sys.stderr.flush()
            finally:
                self._loading = None

    def names(self) -> list[str]:
        self.discover()
        return sorted(self.table)

    def unknown(self, name: str, message: str) -> str:
        """The error text for a name not in the table: ``message``, or why its plugin
        failed to load."""
        self.discover()
        why = self.broken.get(name)
        return f"{self.what} {name!r}: {why}" if why else message

    def __contains__(self, name) -> bool:
        self.discover()
        return name in self.table

    def __getitem__(self, name: str):
        self.discover()
        return self.table[name]

    def items(self):
        self.discover()
        return self.table.items()
