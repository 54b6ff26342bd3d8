"""The one owner of the output folder's layout (OpenSfM's DataSet idea).

Every file the application writes goes through :class:`OutputDir`, which knows where each product
lives, writes it atomically and records it in a manifest::

    OUT/
      calibration.json      K, K before bundle adjustment, image size, method, timings, checks
      diagnosis.json        instead of calibration.json when an acceptance check failed
      sparse.ply            metric points with colours
      cameras.ply           camera frusta
      mesh.ply, mesh.obj    surface mesh
      colmap/               cameras.txt, images.txt, points3D.txt (COLMAP text model)
      report.html           the page a person looks at
      cache/<stage>.npz     one stage's product: its arrays    } a rerun skips a stage whose
      cache/<stage>.json    its other fields + its fingerprint } fingerprint is unchanged
      .sfmcal-manifest.json the files sfmcal wrote here (relative paths)
      .sfmcal-lock          held while a run writes here

Rules that protect a user's data:

- an existing, non-empty folder is refused unless ``overwrite=True`` (``--overwrite``);
- with ``overwrite``, only files listed in the manifest are ever replaced or removed, and only
  when the entry is a plain relative path inside the folder (no absolute path, no ``..``, no
  symbolic link leading out): a file we did not write is never touched, and writing over one of
  the same name is refused;
- a run (:meth:`OutputDir.transaction`) holds the folder's lock (``.sfmcal-lock``: a second run
  into the same folder is refused with exit 4), writes its products into a staging folder and
  moves them into place only when they are complete; then it removes the previous run's
  products it did not replace. An interrupted or failing run leaves the previous result as it
  was (the stage cache is kept: its fingerprints decide whether it is still valid, and an entry
  that cannot be read is recomputed with a warning);
- every write goes to a temporary name in the same folder, is fsync'ed, then renamed over the
  target with :func:`os.replace`; an exception (KeyboardInterrupt included) deletes the temporary
  file and leaves any previous file intact; the temporary files a SIGKILL leaves are removed by
  the next run;
- OS errors on the output side (disk full, read-only file system, permission denied, a file in
  the way) are SfmcalError with exit 4 and one line.

The stage cache stores each stage's product, a dataclass (or a list of them), field by field
(:meth:`OutputDir.save_product` / :meth:`OutputDir.load_product`, by :func:`encode_product` and
:func:`decode_product`): its arrays go to the npz, everything else to the JSON, and loading rebuilds
the same dataclasses with the same values, dtypes and types (bit for bit). The key of an entry is
derived, never versioned by hand: :func:`code_fingerprint` hashes the source of the stage's module,
of the modules of sfmcal it uses (directly or through others), and of the modules defining the
product's dataclasses, with the product's field names and types; the run chains it with the inputs and the settings
(:meth:`pipeline.run.Context.stage_fingerprint`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import inspect
import json
import os
import re
import secrets
import sys
import types
import typing
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline.log import get_logger
from pipeline.errors import OutputError, OutputExistsError, OutputLockedError

log = get_logger("layout")

MANIFEST_NAME = ".sfmcal-manifest.json"
CACHE_DIR = "cache"
CACHE_FORMAT = 1


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str | None = None) -> Iterator[Any]:
    """Write ``path`` all at once or not at all.

    With ``mode=None`` the context yields the temporary :class:`~pathlib.Path` to write to (it
    keeps the target's suffix, so writers that choose a format by extension — ``np.savez``,
    open3d, trimesh — work); with ``mode="w"``/``"wb"`` it yields an open file. On a clean exit
    the temporary file is fsync'ed and renamed over ``path`` (:func:`os.replace`, atomic on
    POSIX); on any exception, KeyboardInterrupt included, it is deleted and the previous
    ``path`` (if any) is left exactly as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")
    fh: IO | None = None
    try:
        if mode is None:
            yield tmp
        else:
            if "w" not in mode:
                raise ValueError(f"atomic_write needs a write mode, got {mode!r}")
            fh = open(tmp, mode, encoding=None if "b" in mode else "utf-8")
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
            fh = None
        if not tmp.exists():
            raise FileNotFoundError(f"nothing was written to the temporary file {tmp}")
        if mode is None:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        if fh is not None:
            fh.close()
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise


def atomic_link(path: str | os.PathLike, target: str | os.PathLike) -> str:
    """Make ``path`` a symbolic link to ``target`` (absolute), or a copy of it where the file system
    refuses links, all at once: under a temporary name in the same folder, then :func:`os.replace`
    (no temporary is left behind). OSError as the system gives it. Returns "symlink" or "copy"."""
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    how = "symlink"
    try:
        try:
            os.symlink(Path(target).absolute(), tmp)
        except OSError:
            how = "copy"
            shutil.copyfile(target, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
    return how


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fingerprint(*parts: Any) -> str:
    """A stable SHA-256 hex digest of ``parts``.

    Accepts numpy arrays (dtype, shape and bytes are hashed), bytes, str, numbers, None, and
    lists/tuples/dicts of those (dict keys sorted). Used to key the stage cache by inputs +
    configuration: ``fingerprint(previous_stage_fp, config_dict)``.
    """
    h = hashlib.sha256()

    def feed(x: Any) -> None:
        if isinstance(x, np.ndarray):
            a = np.ascontiguousarray(x)
            h.update(f"nd{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        elif isinstance(x, (bytes, bytearray)):
            h.update(b"b%d:" % len(x))
            h.update(x)
        elif isinstance(x, dict):
            h.update(b"{")
            for k in sorted(x, key=str):
                feed(str(k))
                feed(x[k])
            h.update(b"}")
        elif isinstance(x, (list, tuple)):
            h.update(b"[%d" % len(x))
            for v in x:
                feed(v)
            h.update(b"]")
        elif isinstance(x, (str, int, float, bool, np.generic)) or x is None:
            s = json.dumps(x.item() if isinstance(x, np.generic) else x)
            h.update(f"s{len(s)}:{s}".encode())
        elif isinstance(x, os.PathLike):
            feed(os.fspath(x))
        else:
            raise TypeError(f"cannot fingerprint {type(x).__name__}")

    for p in parts:
        feed(p)
    return h.hexdigest()


# ---------------------------------------------------------------------------- the products' codec
#: the packages whose dataclasses a cache entry may hold (anything else is refused on load)
_PRODUCT_PACKAGES = ("pipeline", "sfmcal")


def encode_product(product: Any) -> tuple[dict[str, np.ndarray], Any]:
    """A product (a dataclass, a list of them, ...) -> ``(arrays, tree)`` for the stage cache.

    ``arrays``: ``{"a<k>": ndarray}``, every array of the product in the order met; ``tree``: a
    JSON-serialisable description of the rest, field by field, where an array is ``{"@array": k}``.
    Handled: dataclasses of :data:`_PRODUCT_PACKAGES` (every field, in declaration order), numpy
    arrays (not object arrays) and scalars (dtype kept), None, bool, int, float (NaN and inf
    included), str, tuples, lists and dicts (any hashable keys of these kinds, in their order).
    TypeError for anything else: a product is plain data.
    """
    arrays: dict[str, np.ndarray] = {}

    def enc(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            if x.dtype == object:
                raise TypeError("object arrays cannot be cached")
            key = f"a{len(arrays)}"
            arrays[key] = x
            return {"@array": key}
        if isinstance(x, np.generic):
            return {"@scalar": x.dtype.str, "v": enc(x.item())}
        if x is None or isinstance(x, (bool, int, str)):
            return x
        if isinstance(x, float):
            return x if np.isfinite(x) else {"@float": repr(x)}
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            cls = type(x)
            if cls.__module__.split(".")[0] not in _PRODUCT_PACKAGES:
                raise TypeError(f"cannot cache a {cls.__module__}.{cls.__qualname__}")
            return {"@dataclass": f"{cls.__module__}:{cls.__qualname__}",
                    "fields": {f.name: enc(getattr(x, f.name)) for f in dataclasses.fields(x)}}
        if isinstance(x, tuple):
            return {"@tuple": [enc(v) for v in x]}
        if isinstance(x, list):
            return [enc(v) for v in x]
        if isinstance(x, dict):
            return {"@dict": [[enc(k), enc(v)] for k, v in x.items()]}
        raise TypeError(f"cannot cache a {type(x).__name__}")

    return arrays, enc(product)


def _product_class(name: str) -> type:
    """The dataclass ``module:qualname`` of a cache entry (only of :data:`_PRODUCT_PACKAGES`)."""
    module, _, qualname = name.partition(":")
    if module.split(".")[0] not in _PRODUCT_PACKAGES:
        raise ValueError(f"it names a class outside sfmcal: {name!r}")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise ValueError(f"{name!r} is not a dataclass")
    return obj


def decode_product(arrays: dict[str, np.ndarray], tree: Any) -> Any:
    """Inverse of :func:`encode_product`: the same dataclasses, arrays, scalars and containers.

    Dataclasses are rebuilt through their constructor (init fields; the others set after it).
    ValueError when the tree does not describe a product (an unknown class, a missing field).
    """
    def dec(x: Any) -> Any:
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict):
            return x
        if "@array" in x:
            return arrays[x["@array"]]
        if "@scalar" in x:
            return np.dtype(x["@scalar"]).type(dec(x["v"]))
        if "@float" in x:
            return float(x["@float"])
        if "@tuple" in x:
            return tuple(dec(v) for v in x["@tuple"])
        if "@dict" in x:
            return {_hashable(dec(k)): dec(v) for k, v in x["@dict"]}
        if "@dataclass" in x:
            cls = _product_class(x["@dataclass"])
            values = {k: dec(v) for k, v in x["fields"].items()}
            declared = {f.name: f for f in dataclasses.fields(cls)}
            if set(values) != set(declared):
                raise ValueError(f"its {cls.__qualname__} has the fields {sorted(values)}, the class {sorted(declared)}")
            obj = cls(**{k: v for k, v in values.items() if declared[k].init})
            for k, v in values.items():
                if not declared[k].init:
                    object.__setattr__(obj, k, v)
            return obj
        raise ValueError(f"unknown entry {sorted(x)[:3]}")

    return dec(tree)


def _hashable(key: Any) -> Any:
    return tuple(_hashable(v) for v in key) if isinstance(key, list) else key


def _dataclasses_in(tp: Any, seen: set) -> None:
    """Every dataclass reachable from the annotation ``tp`` (its fields' annotations, recursively)."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if tp in seen:
            return
        seen.add(tp)
        try:
            hints = typing.get_type_hints(tp, sys.modules[tp.__module__].__dict__)
        except (NameError, TypeError, KeyError):  # an annotation that does not resolve: its text is hashed
            hints = {}
        for f in dataclasses.fields(tp):
            _dataclasses_in(hints.get(f.name), seen)
        return
    for arg in typing.get_args(tp):
        _dataclasses_in(arg, seen)


@functools.lru_cache(maxsize=None)
def _module_source(name: str) -> str:
    module = sys.modules.get(name) or importlib.import_module(name)
    try:
        return inspect.getsource(module)
    except (OSError, TypeError):  # pragma: no cover - a module without a source file
        return name


def _modules_used(module: types.ModuleType) -> set[str]:
    """The modules of sfmcal (``pipeline.*``, ``sfmcal.*``) that ``module`` uses: those it imports at its top and
    those defining the functions and classes it imports by name, and theirs in turn (the closure;
    ``module`` included)."""
    used: set[str] = set()
    todo = [module.__name__]
    while todo:
        name = todo.pop()
        if name in used:
            continue
        used.add(name)
        for value in vars(sys.modules[name]).values():
            dep = value.__name__ if isinstance(value, types.ModuleType) else getattr(value, "__module__", None)
            if isinstance(dep, str) and dep.split(".")[0] in _PRODUCT_PACKAGES and dep in sys.modules:
                todo.append(dep)
    return used


def code_fingerprint(module: str, product_type: Any) -> str:
    """SHA-256 hex of what decides a stage's product besides its inputs and settings: the source of
    the stage's module ``module`` and of every module of sfmcal it uses (:func:`_modules_used`), and,
    for every dataclass reachable from the annotation ``product_type`` (e.g. ``list[Features]``),
    its module's source and its field names and annotations. Editing any of them changes the key of
    the stage's cache entry and of every stage after it (the keys are chained), so no version number
    has to be bumped by hand."""
    mod = sys.modules.get(module) or importlib.import_module(module)
    classes: set = set()
    _dataclasses_in(product_type, classes)
    names = sorted(_modules_used(mod) | {module} | {c.__module__ for c in classes})
    schema = sorted((f"{c.__module__}:{c.__qualname__}", [(f.name, str(f.type)) for f in dataclasses.fields(c)])
                    for c in classes)
    return fingerprint(str(product_type), schema, [(n, _module_source(n)) for n in names])


#: the lock file of a run (``fcntl.flock``): a second run into the same folder is refused
LOCK_NAME = ".sfmcal-lock"
#: a run's products are written into ``OUT/.sfmcal-staging-<pid>-<hex>/`` and moved into place
#: when they are complete (:meth:`OutputDir.transaction`)
STAGING_PREFIX = ".sfmcal-staging-"
_STAGING_RE = re.compile(r"^\.sfmcal-staging-\d+-[0-9a-f]{8}$")
#: the temporary names of :func:`atomic_write`: ``.<stem>.tmp-<pid>-<8 hex><suffix>``
_TMP_RE = re.compile(r"^\..*\.tmp-\d+-[0-9a-f]{8}(\.[A-Za-z0-9]+)?$")
#: names at the top of the folder that are the folder's own machinery, never products
_RESERVED = frozenset({MANIFEST_NAME, LOCK_NAME})


def output_error(err: OSError, path: str | os.PathLike, doing: str = "write") -> OutputError:
    """An OS error on the output side as the one-line SfmcalError (exit 4) a user can act on."""
    import errno

    code = getattr(err, "errno", None)
    why = {
        errno.ENOSPC: "the disk is full; free some space",
        errno.EROFS: "the file system is read-only; choose a writable output folder with -o",
        errno.EACCES: "permission denied; choose a folder you can write to with -o",
        errno.EPERM: "operation not permitted; choose a folder you can write to with -o",
        errno.ENOTDIR: "a part of the path is a file, not a folder; choose another output folder with -o",
        errno.EEXIST: "something of that name is in the way; move it or choose another output folder with -o",
        errno.EISDIR: "a folder of that name is in the way; move it or choose another output folder with -o",
        errno.ENAMETOOLONG: "the path is too long; choose a shorter output folder with -o",
        errno.ELOOP: "too many symbolic links; choose another output folder with -o",
    }.get(code)
    if code == getattr(errno, "EDQUOT", -1):
        why = "the disk quota is exceeded; free some space"
    if why is None:
        why = f"{err.strerror or err}; check the output folder or choose another with -o"
    return OutputError(f"cannot {doing} '{path}': {why}")


def _confined(rel: Any) -> str | None:
    """``rel`` as a clean relative POSIX path inside the folder, or None if it is not one.

    A manifest entry is only trusted when it is a relative path of plain names: no absolute
    path, no ``..`` or ``.``, no empty part, no backslash, not the folder's own machinery.
    """
    if not isinstance(rel, str) or not rel or "\\" in rel or "\x00" in rel:
        return None
    if rel.startswith("/") or os.path.isabs(rel):
        return None
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return None
    if rel in _RESERVED or _STAGING_RE.match(parts[0]):
        return None
    return rel


class _Named:
    """A named product of the output folder: ``OutputDir.<name>`` is ``OutputDir.path / relative``
    (a read-only attribute, documented by ``doc``)."""

    def __init__(self, relative: str, doc: str):
        self.relative = relative
        self.__doc__ = doc

    def __get__(self, obj, owner=None):
        return self if obj is None else obj.path / self.relative


class OutputDir:
    """The output folder of one run: named paths, atomic writes, manifest and stage cache.

    Parameters
    ----------
    path:
        The folder (created on the first write, with its parents).
    overwrite:
        Allow an existing non-empty folder; only our own files (the manifest's) are replaced.

    Raises
    ------
    SfmcalError (EXIT_OUTPUT)
        ``path`` is a file or a broken symbolic link, one of its parents is a file, or it is an
        existing non-empty folder and ``overwrite`` is False.
    """

    def __init__(self, path: str | os.PathLike, overwrite: bool = False):
        # absolute from the start: every product path below is built from it, and a relative
        # one would be joined to itself again wherever a product path is made relative
        self.path = Path(path).absolute()
        self.overwrite = bool(overwrite)
        self._opened = False
        self._staging: Path | None = None  # inside a transaction: where products are written
        self._staged: set[str] = set()
        self._lock_fd: int | None = None
        if self.path.is_symlink() and not self.path.exists():
            raise OutputError(f"output path '{self.path}' is a broken symbolic link (to "
                              f"'{os.readlink(self.path)}'); remove it or choose another folder with -o")
        if self.path.exists() and not self.path.is_dir():
            raise OutputError(
                f"output path '{self.path}' is a file, not a folder; choose another folder with -o",
            )
        for parent in self.path.parents:  # the first existing ancestor must be a folder
            if parent.exists() or parent.is_symlink():
                if not parent.is_dir():
                    raise OutputError(f"cannot create the output folder '{self.path}': '{parent}' is a file, "
                                      "not a folder; choose another folder with -o")
                break
        try:
            non_empty = self.path.is_dir() and any(self.path.iterdir())
        except OSError as e:
            raise output_error(e, self.path, "read the output folder") from e
        if non_empty and not self.overwrite:
            raise OutputExistsError(f"output folder '{self.path}' exists and is not empty")
        self._owned: set[str] = self._read_manifest()

    # ------------------------------------------------------------------ named paths
    calibration_json = _Named("calibration.json", "The accepted calibration (pipeline/calibration_json.py).")
    diagnosis_json = _Named("diagnosis.json", "Every acceptance check of a result that failed one "
                            "(written instead of calibration.json).")
    sparse_ply = _Named("sparse.ply", "The metric points.")
    cameras_ply = _Named("cameras.ply", "The camera centres and axes.")
    mesh_ply = _Named("mesh.ply", "The mesh (PLY).")
    mesh_obj = _Named("mesh.obj", "The mesh (OBJ).")
    colmap_dir = _Named("colmap", "The COLMAP project: sparse/0 and images/.")
    report_html = _Named("report.html", "The run's report.")
    cache_dir = _Named(CACHE_DIR, "The stage cache.")

    @property
    def manifest_path(self) -> Path:
        return self.path / MANIFEST_NAME

    def stage_paths(self, name: str) -> tuple[Path, Path]:
        """``(cache/<name>.npz, cache/<name>.json)`` of a stage."""
        if not name or "/" in name or "\\" in name or name.startswith("."):
            raise ValueError(f"bad stage name {name!r}")
        return self.cache_dir / f"{name}.npz", self.cache_dir / f"{name}.json"

    # ------------------------------------------------------------------ manifest
    def _read_manifest(self) -> set[str]:
        try:
            data = json.loads(self.manifest_path.read_text(encoding="utf-8"))
            entries = data.get("files", [])
            if not isinstance(entries, list):
                raise ValueError("'files' is not a list")
        except FileNotFoundError:
            self._links = set()
            return set()
        except (OSError, ValueError, AttributeError):
            log.warning(f"ignoring unreadable {self.manifest_path}; no file there counts as sfmcal's")
            self._links = set()
            return set()
        owned = {c for c in map(_confined, entries) if c is not None}
        links = data.get("links", []) if isinstance(data, dict) else []
        self._links = {c for c in map(_confined, links if isinstance(links, list) else []) if c is not None} & owned
        if len(owned) < len(entries):
            bad = [e for e in entries if _confined(e) is None]
            log.warning(f"ignoring {len(bad)} entries of {self.manifest_path} that are not plain paths inside the "
                        f"folder ({', '.join(repr(b) for b in bad[:3])}{' ...' if len(bad) > 3 else ''}); "
                        "they are never removed")
        return owned

    def _write_manifest(self) -> None:
        doc = {"tool": "sfmcal", "format": 1, "files": sorted(self._owned),
               "links": sorted(self._links & self._owned)}
        with atomic_write(self.manifest_path, "w") as f:
            json.dump(doc, f, indent=1)

    def _rel(self, path: Path) -> str:
        """``path``'s relative POSIX path in the folder, its last part not followed if a link.

        Raises SfmcalError (EXIT_OUTPUT) when ``path`` is outside the folder or leads out of it
        through a symbolic link.
        """
        path = Path(path)
        if not path.is_absolute():
            path = self.path / path
        root = self.path.resolve()
        try:
            rel = (path.parent.resolve().relative_to(root) / path.name).as_posix()
        except ValueError:
            raise OutputError(f"'{path}' is not inside the output folder '{self.path}' (a symbolic link leading "
                              "out of it?); sfmcal writes only inside -o") from None
        if _confined(rel) is None and rel not in _RESERVED:
            raise OutputError(f"'{path}' is not a path inside the output folder '{self.path}'")
        return rel

    def owns(self, path: str | os.PathLike) -> bool:
        """True if ``path`` (inside the folder) was written by sfmcal (is in the manifest)."""
        return self._rel(Path(path)) in self._owned

    @property
    def run_files(self) -> list[str]:
        """Relative paths of the products this run has written so far, sorted: inside
        :meth:`transaction` the staged ones (what :meth:`commit` will put in place), outside it
        the manifest's files. The cache is not included."""
        files = self._staged if self._staging is not None else self._owned
        return sorted(f for f in files if f.split("/", 1)[0] != CACHE_DIR)

    @property
    def owned_files(self) -> list[str]:
        """Relative paths of the files sfmcal wrote here, sorted."""
        return sorted(self._owned)

    def _removable(self, rel: str) -> Path | None:
        """The path of manifest entry ``rel`` if it may be removed: a regular file (not a link)
        whose folder is inside ours (no symbolic link on the way leads out), or a symbolic link
        that :meth:`link` made (the manifest's ``links``: removing a link never touches its
        target); else None."""
        p = self.path / rel
        try:
            p.parent.resolve().relative_to(self.path.resolve())
        except (ValueError, OSError):
            return None
        if p.is_symlink():
            return p if rel in self._links else None
        return p if p.is_file() else None

    def _remove_products(self, rels: list[str]) -> list[str]:
        """Remove the given manifest entries (never the cache) that are safe to remove."""
        removed = []
        for rel in sorted(rels):
            if rel.split("/", 1)[0] == CACHE_DIR:
                continue
            p = self._removable(rel)
            if p is not None:
                p.unlink()
                removed.append(rel)
            self._owned.discard(rel)
        for rel in sorted({r.rsplit("/", 1)[0] for r in removed if "/" in r}, reverse=True):
            try:
                (self.path / rel).rmdir()  # only if now empty
            except OSError:
                pass
        if removed:
            log.debug(f"removed {len(removed)} files of a previous run: {', '.join(removed)}")
        return removed

    def open(self) -> None:
        """Create the folder and its manifest.

        Inside :meth:`transaction` (what :func:`pipeline.run.run_pipeline` uses) it also takes
        the folder's lock (a second run is refused, exit 4) and removes what an interrupted run
        of ours left behind (``.tmp-`` files of :func:`atomic_write`, staging folders); the
        previous products stay until the new ones are complete. Outside a transaction, under
        ``overwrite``, the previous products (the manifest's files outside ``cache/``) are
        removed here. Files we did not write are never touched. Calling it again does nothing.
        """
        if self._opened:
            return
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            if self._staging is not None:
                self._lock()
                self._remove_leftovers()
            cache = self.cache_dir
            if (cache.exists() or cache.is_symlink()) and not (cache.is_dir() and not cache.is_symlink()):
                raise OutputError(f"'{cache}' is in the way of sfmcal's stage cache (it is a "
                                  f"{'symbolic link' if cache.is_symlink() else 'file'}, not sfmcal's folder); "
                                  "move it away or choose another output folder with -o")
            if self._staging is None:
                self._remove_products(list(self._owned))
            self._write_manifest()
        except OSError as e:
            self._unlock()
            raise output_error(e, self.path, "write to the output folder") from e
        except BaseException:
            self._unlock()
            raise
        self._opened = True

    # ------------------------------------------------------------------ lock, leftovers
    def _lock(self) -> None:
        """Take ``OUT/.sfmcal-lock`` (flock, not waiting); SfmcalError EXIT_OUTPUT if another run has it."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            return
        path = self.path / LOCK_NAME
        for _ in range(5):
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                try:
                    other = os.read(fd, 32).decode("ascii", "replace").strip()
                finally:
                    os.close(fd)
                raise OutputLockedError(
                    f"another sfmcal run{f' (process {other})' if other else ''} is writing into '{self.path}'") from None
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file the previous holder removed as we opened it
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                self._lock_fd = fd
                return
            os.close(fd)
        raise OutputError(f"could not take the lock of '{self.path}'; is another sfmcal run starting there?")

    def _unlock(self) -> None:
        if self._lock_fd is None:
            return
        try:
            (self.path / LOCK_NAME).unlink()
        except OSError:
            pass
        os.close(self._lock_fd)  # releases the flock
        self._lock_fd = None

    def _remove_leftovers(self) -> None:
        """Under the lock: remove the temporary files and staging folders of interrupted runs."""
        import shutil

        stale = []
        for folder in (self.path, self.cache_dir, self.colmap_dir):
            if not folder.is_dir() or folder.is_symlink():
                continue
            for p in folder.iterdir():
                if _TMP_RE.match(p.name) and p.is_file() and not p.is_symlink():
                    p.unlink()
                    stale.append(p)
        for p in self.path.iterdir():
            if _STAGING_RE.match(p.name) and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
                stale.append(p)
        if stale:
            log.info(f"removed {len(stale)} temporary files of an interrupted run: "
                     + ", ".join(p.relative_to(self.path).as_posix() for p in stale[:3])
                     + (" ..." if len(stale) > 3 else ""))

    # ------------------------------------------------------------------ the transaction
    @contextmanager
    def transaction(self) -> Iterator[OutputDir]:
        """A run's writes, all or nothing for the products.

        Inside it the folder is locked (at :meth:`open`), the stage cache is written in place
        (each entry atomically, keyed by its fingerprint), and every other file is written into
        a staging folder. On a clean exit :meth:`commit` moves the new products into place and
        only then removes the previous run's products that this run did not write again; on an
        exception (KeyboardInterrupt included) the staging folder is deleted and the previous
        products are left exactly as they were. The lock is released either way.
        """
        if self._staging is not None:
            raise RuntimeError("OutputDir.transaction() is not reentrant")
        self._staging = self.path / f"{STAGING_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
        self._staged = set()
        try:
            yield self
            self.commit()
        finally:
            self._discard()
            self._staging = None
            self._unlock()

    def _staged_path(self, rel: str) -> Path:
        return self._staging / rel  # type: ignore[operator]

    def commit(self) -> None:
        """Move the staged products into place, then remove the previous products not replaced.

        The manifest lists old and new files while the renames happen, so even a kill in
        between leaves only files of ours that a rerun recognises. Called by
        :meth:`transaction` on success; callers may call it earlier to keep what was written
        so far (the run that ends with a diagnosis.json does). Does nothing outside a transaction.
        """
        if self._staging is None or not self._opened:
            return
        staged = sorted(self._staged)
        previous = [r for r in self._owned if r.split("/", 1)[0] != CACHE_DIR and r not in self._staged]
        try:
            for rel in staged:  # refuse before anything moves
                self._check_target(self.path / rel, rel)
            self._owned |= set(staged)
            self._write_manifest()
            for rel in staged:
                final = self.path / rel
                final.parent.mkdir(parents=True, exist_ok=True)
                os.replace(self._staged_path(rel), final)
                _fsync_dir(final.parent)
            self._staged = set()
            self._remove_products(previous)
            self._write_manifest()
        except OSError as e:
            raise output_error(e, self.path, "move the new results into") from e
        self._discard()

    def _discard(self) -> None:
        """Delete the staging folder (only files this run wrote are in it)."""
        import shutil

        if self._staging is not None and self._staging.is_dir() and not self._staging.is_symlink():
            shutil.rmtree(self._staging, ignore_errors=True)
        self._staged = set()

    # ------------------------------------------------------------------ writing
    def _check_target(self, path: Path, rel: str) -> None:
        """Refuse (EXIT_OUTPUT) to write ``path`` over something we did not write."""
        here = self.path
        for part in rel.split("/")[:-1]:  # every folder on the way must be a plain folder
            here = here / part
            if here.is_symlink() or (here.exists() and not here.is_dir()):
                raise OutputError(f"'{here}' is in the way (a {'symbolic link' if here.is_symlink() else 'file'} "
                                  "sfmcal did not write where it keeps its own folder); move it away or choose "
                                  "another output folder with -o")
        ours_link = path.is_symlink() and rel in self._links  # a link :meth:`link` made
        if (path.exists() or path.is_symlink()) and (rel not in self._owned or (path.is_symlink() and not ours_link)
                                                     or (path.is_dir() and not path.is_symlink())):
            raise OutputError(
                f"'{path}' was not written by sfmcal and would be replaced; move it away or choose "
                "another output folder with -o",
            )

    @contextmanager
    def atomic_write(self, path: str | os.PathLike, mode: str | None = None) -> Iterator[Any]:
        """:func:`atomic_write` of a file inside the folder, recorded in the manifest.

        ``path`` may be relative to the folder. Refuses (SfmcalError EXIT_OUTPUT) to replace a
        file of the same name that sfmcal did not write. Inside :meth:`transaction`, files
        outside ``cache/`` go to the staging folder until :meth:`commit`. OS errors (disk
        full, read-only, permission) become SfmcalError EXIT_OUTPUT.
        """
        self.open()
        path = Path(path)
        if not path.is_absolute():
            path = self.path / path
        rel = self._rel(path)
        if rel in _RESERVED:
            raise ValueError("the manifest and the lock are written by OutputDir itself")
        self._check_target(path, rel)
        staged = self._staging is not None and rel.split("/", 1)[0] != CACHE_DIR
        target = self._staged_path(rel) if staged else path
        try:
            with atomic_write(target, mode) as handle:
                yield handle
            if staged:
                self._staged.add(rel)
            else:
                self._owned.add(rel)
                self._write_manifest()
        except OSError as e:
            raise output_error(e, path) from e

    def link(self, path: str | os.PathLike, target: str | os.PathLike) -> str:
        """Make ``path`` (inside the folder) a symbolic link to ``target`` (an input file outside
        it, e.g. an image of the COLMAP project's ``images/``), or a copy of it where the file
        system refuses links; atomically (a temporary name, then a rename), recorded in the
        manifest as a link of ours, staged like every product inside :meth:`transaction`.
        Refuses (SfmcalError EXIT_OUTPUT) to replace a file sfmcal did not write. Returns
        "symlink" or "copy"."""
        self.open()
        path = Path(path)
        if not path.is_absolute():
            path = self.path / path
        rel = self._rel(path)
        if rel in _RESERVED or rel.split("/", 1)[0] == CACHE_DIR:
            raise ValueError(f"{rel!r} cannot be a link")
        self._check_target(path, rel)
        staged = self._staging is not None
        try:
            how = atomic_link(self._staged_path(rel) if staged else path, target)
        except OSError as e:
            raise output_error(e, path) from e
        if how == "symlink":
            self._links.add(rel)
        else:
            self._links.discard(rel)
        if staged:
            self._staged.add(rel)
        else:
            self._owned.add(rel)
            self._write_manifest()
        return how

    def location(self, path: str | os.PathLike) -> Path:
        """Where a product (file or folder) of this run can be read now: inside a transaction,
        under the staging folder if this run has written it there; else its place in the folder.
        (Reading back a product of the same run, e.g. the COLMAP model for the undistorter.)"""
        path = Path(path)
        if not path.is_absolute():
            path = self.path / path
        if self._staging is not None:
            rel = self._rel(path)
            if rel in self._staged or any(r.startswith(rel.rstrip("/") + "/") for r in self._staged):
                return self._staged_path(rel)
        return path

    def write_json(self, path: str | os.PathLike, obj: Any) -> Path:
        """Write ``obj`` as indented JSON, atomically. Returns the absolute path."""
        path = Path(path) if Path(path).is_absolute() else self.path / path
        with self.atomic_write(path, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")
        return path

    # ------------------------------------------------------------------ stage cache
    def save_stage(
        self, name: str, arrays: dict[str, np.ndarray], meta: dict, *, fingerprint: str
    ) -> None:
        """Cache one stage's results: ``cache/<name>.npz`` (arrays), then ``cache/<name>.json``.

        ``meta`` must be JSON-serialisable. The JSON is written last, so a JSON whose
        fingerprint matches always has its complete npz beside it.
        """
        npz, js = self.stage_paths(name)
        arrays = {str(k): np.asarray(v) for k, v in arrays.items()}
        for a in arrays.values():
            if a.dtype == object:
                raise TypeError(f"stage {name!r}: object arrays cannot be cached")
        with self.atomic_write(npz) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        doc = {
            "stage": name,
            "format": CACHE_FORMAT,
            "fingerprint": fingerprint,
            "arrays": sorted(arrays),
            "meta": meta,
        }
        self.write_json(js, doc)

    def load_stage(self, name: str, fingerprint: str) -> tuple[dict[str, np.ndarray], dict] | None:
        """``(arrays, meta)`` cached by :meth:`save_stage` under this ``fingerprint``, else None.

        None when nothing is cached, the fingerprint differs (inputs or configuration changed),
        or the files cannot be read (truncated, bit-flipped, not a zip: a one-line warning says
        so); the caller then recomputes the stage and overwrites the entry.
        """
        npz, js = self.stage_paths(name)
        if not (npz.is_file() and js.is_file()) or not (self.owns(npz) and self.owns(js)):
            return None
        try:
            doc = json.loads(js.read_text(encoding="utf-8"))
            if not isinstance(doc, dict) or doc.get("format") != CACHE_FORMAT or doc.get("fingerprint") != fingerprint:
                return None
            with np.load(npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if sorted(arrays) != sorted(doc.get("arrays", [])):
                raise ValueError(f"it holds the arrays {sorted(arrays)}, its index lists {doc.get('arrays')}")
            meta = doc.get("meta", {})
            if not isinstance(meta, dict):
                raise ValueError("its meta data is not a JSON object")
            return arrays, meta
        except Exception as e:  # noqa: BLE001 - zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError...
            why = " ".join(f"{type(e).__name__}: {e}".split())[:160]
            log.warning(f"the cache entry {npz.relative_to(self.path).as_posix()} cannot be read ({why}); "
                        f"recomputing the {name} stage")
            return None

    def save_product(self, name: str, product: Any, *, fingerprint: str) -> None:
        """Cache stage ``name``'s product (a dataclass, a list of them...: :func:`encode_product`)
        under ``fingerprint``, through :meth:`save_stage` (its arrays in the npz, the rest in the JSON)."""
        arrays, tree = encode_product(product)
        self.save_stage(name, arrays, {"product": tree}, fingerprint=fingerprint)

    def load_product(self, name: str, product_type: Any, fingerprint: str) -> Any | None:
        """The product :meth:`save_product` cached for stage ``name`` under ``fingerprint``, rebuilt
        (:func:`decode_product`), else None (nothing cached, another fingerprint, or an entry that
        cannot be read or is not a ``product_type``: a one-line warning, and the stage is recomputed)."""
        hit = self.load_stage(name, fingerprint)
        if hit is None:
            return None
        arrays, meta = hit
        origin = typing.get_origin(product_type) or product_type
        try:
            product = decode_product(arrays, meta["product"])
            if not isinstance(product, origin):
                raise ValueError(f"it holds a {type(product).__name__}, not a {origin.__name__}")
            return product
        except Exception as e:  # noqa: BLE001 - KeyError, ValueError, TypeError, AttributeError, ImportError...
            why = " ".join(f"{type(e).__name__}: {e}".split())[:160]
            log.warning(f"the cache entry {CACHE_DIR}/{name}.npz cannot be read ({why}); recomputing the {name} stage")
            return None


T = typing.TypeVar("T")


class StageCache:
    """One stage's entry of the stage cache: ``OUT/cache/<name>.*`` under ``key``.

    ``key`` is the stage's fingerprint (:meth:`pipeline.run.Context.stage_fingerprint`: the
    previous stage's, the stage's settings and :func:`code_fingerprint`); ``product_type`` the
    annotation of what the stage makes (``list[Features]``, ``TwoViewResult``...); ``on_hit`` is
    called when the product comes from the cache. ``hit``: it did.
    """

    def __init__(self, out: OutputDir, name: str, key: str, product_type: Any,
                 on_hit: typing.Callable[[], None] | None = None) -> None:
        self.out, self.name, self.key, self.product_type = out, name, key, product_type
        self.on_hit = on_hit
        self.hit = False

    def fetch(self, compute: typing.Callable[[], T], valid: typing.Callable[[T], bool] | None = None) -> T:
        """The cached product if there is one under the key (and ``valid(product)``), else
        ``compute()``, saved under the key (:meth:`OutputDir.save_product`) and returned."""
        product = self.out.load_product(self.name, self.product_type, self.key)
        if product is not None and (valid is None or valid(product)):
            self.hit = True
            if self.on_hit is not None:
                self.on_hit()
            return product
        product = compute()
        self.out.save_product(self.name, product, fingerprint=self.key)
        return product
