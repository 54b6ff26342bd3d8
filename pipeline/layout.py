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
      cache/<stage>.npz     one stage's arrays   } a rerun skips a stage whose fingerprint
      cache/<stage>.json    its meta+fingerprint } (inputs + configuration) is unchanged
      .sfmcal-manifest.json the files sfmcal wrote here (relative paths)

Rules that protect a user's data:

- an existing, non-empty folder is refused unless ``overwrite=True`` (``--overwrite``);
- with ``overwrite``, only files listed in the manifest are ever replaced or removed: our previous
  products are removed when the folder is first written to (the stage cache is kept, its
  fingerprints decide whether it is still valid); a file we did not write is never touched, and
  writing over one of the same name is refused;
- every write goes to a temporary name in the same folder, is fsync'ed, then renamed over the
  target with :func:`os.replace`; an exception (KeyboardInterrupt included) deletes the temporary
  file and leaves any previous file intact.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline.log import get_logger
from sfmcal.errors import EXIT_OUTPUT, SfmcalError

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
        ``path`` is a file, or an existing non-empty folder and ``overwrite`` is False.
    """

    def __init__(self, path: str | os.PathLike, overwrite: bool = False):
        # absolute from the start: every product path below is built from it, and a relative
        # one would be joined to itself again wherever a product path is made relative
        self.path = Path(path).absolute()
        self.overwrite = bool(overwrite)
        self._opened = False
        if self.path.exists() and not self.path.is_dir():
            raise SfmcalError(
                f"output path '{self.path}' is a file, not a folder; choose another folder with -o",
                EXIT_OUTPUT,
            )
        if self.path.is_dir() and any(self.path.iterdir()) and not self.overwrite:
            raise SfmcalError(
                f"output folder '{self.path}' exists and is not empty; pass --overwrite to replace "
                "sfmcal's own files in it (yours are kept) or choose another folder with -o",
                EXIT_OUTPUT,
            )
        self._owned: set[str] = self._read_manifest()

    # ------------------------------------------------------------------ named paths
    @property
    def calibration_json(self) -> Path:
        return self.path / "calibration.json"

    @property
    def diagnosis_json(self) -> Path:
        """Every acceptance check of a result that failed one (written instead of calibration.json)."""
        return self.path / "diagnosis.json"

    @property
    def sparse_ply(self) -> Path:
        return self.path / "sparse.ply"

    @property
    def cameras_ply(self) -> Path:
        return self.path / "cameras.ply"

    @property
    def mesh_ply(self) -> Path:
        return self.path / "mesh.ply"

    @property
    def mesh_obj(self) -> Path:
        return self.path / "mesh.obj"

    @property
    def colmap_dir(self) -> Path:
        return self.path / "colmap"

    @property
    def report_html(self) -> Path:
        return self.path / "report.html"

    @property
    def cache_dir(self) -> Path:
        return self.path / CACHE_DIR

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
            return {str(p) for p in data.get("files", [])}
        except FileNotFoundError:
            return set()
        except (OSError, ValueError, AttributeError):
            log.warning(f"ignoring unreadable {self.manifest_path}; no file there counts as sfmcal's")
            return set()

    def _write_manifest(self) -> None:
        doc = {"tool": "sfmcal", "format": 1, "files": sorted(self._owned)}
        with atomic_write(self.manifest_path, "w") as f:
            json.dump(doc, f, indent=1)

    def _rel(self, path: Path) -> str:
        path = Path(path)
        if not path.is_absolute():
            path = self.path / path
        try:
            rel = path.resolve().relative_to(self.path.resolve())
        except ValueError:
            raise ValueError(f"{path} is not inside the output folder {self.path}") from None
        return rel.as_posix()

    def owns(self, path: str | os.PathLike) -> bool:
        """True if ``path`` (inside the folder) was written by sfmcal (is in the manifest)."""
        return self._rel(Path(path)) in self._owned

    @property
    def owned_files(self) -> list[str]:
        """Relative paths of the files sfmcal wrote here, sorted."""
        return sorted(self._owned)

    def open(self) -> None:
        """Create the folder and its manifest; under ``overwrite``, remove our previous products.

        Called by the first write; calling it again does nothing. Previous products are the
        manifest's files outside ``cache/`` — files we did not write are never touched.
        """
        if self._opened:
            return
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            removed = []
            for rel in sorted(self._owned):
                if rel.split("/", 1)[0] == CACHE_DIR:
                    continue
                p = self.path / rel
                if p.is_file() or p.is_symlink():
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
            self._write_manifest()
        except PermissionError as e:
            raise SfmcalError(
                f"cannot write to output folder '{self.path}' ({e.strerror}); choose a writable folder with -o",
                EXIT_OUTPUT,
            ) from e
        self._opened = True

    # ------------------------------------------------------------------ writing
    @contextmanager
    def atomic_write(self, path: str | os.PathLike, mode: str | None = None) -> Iterator[Any]:
        """:func:`atomic_write` of a file inside the folder, recorded in the manifest.

        ``path`` may be relative to the folder. Refuses (SfmcalError EXIT_OUTPUT) to replace a
        file of the same name that sfmcal did not write.
        """
        self.open()
        path = Path(path)
        if not path.is_absolute():
            path = self.path / path
        rel = self._rel(path)
        if rel == MANIFEST_NAME:
            raise ValueError("the manifest is written by OutputDir itself")
        if path.exists() and rel not in self._owned:
            raise SfmcalError(
                f"'{path}' was not written by sfmcal and would be replaced; move it away or choose "
                "another output folder with -o",
                EXIT_OUTPUT,
            )
        with atomic_write(path, mode) as target:
            yield target
        self._owned.add(rel)
        self._write_manifest()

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
        or the files are unreadable; the caller then recomputes the stage.
        """
        npz, js = self.stage_paths(name)
        if not (npz.is_file() and js.is_file()) or not (self.owns(npz) and self.owns(js)):
            return None
        try:
            doc = json.loads(js.read_text(encoding="utf-8"))
            if doc.get("format") != CACHE_FORMAT or doc.get("fingerprint") != fingerprint:
                return None
            with np.load(npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if sorted(arrays) != sorted(doc.get("arrays", [])):
                return None
            return arrays, doc.get("meta", {})
        except (OSError, ValueError, KeyError) as e:
            log.debug(f"cache of stage {name!r} unreadable ({e}); recomputing")
            return None
