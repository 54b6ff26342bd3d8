"""``--undistort``: undistorted images and a PINHOLE COLMAP model beside them, for the tools that
accept pinhole cameras only (gaussian-splatting's ``train.py``, many NeRF loaders).

COLMAP's own image undistorter does the work (``pycolmap.undistort_images``, the code of
``colmap image_undistorter``): from ``OUT/colmap/sparse/0`` and ``OUT/colmap/images`` it resamples
every registered image through the lens model onto a pinhole camera (fx, fy kept, the image size
and principal point chosen so that no undistorted pixel is left blank — COLMAP's ``blank_pixels = 0``
default) and writes the model with that camera. The result is laid out as a COLMAP project::

    OUT/undistorted/images/<name>      the undistorted images (same names, same file type)
    OUT/undistorted/sparse/0/          cameras.bin (one PINHOLE camera), images.bin, points3D.bin, ...

so ``train.py -s OUT/undistorted`` opens it as it is. A pinhole run has nothing to undistort: the
images are resampled through the identity (COLMAP still writes them) and the camera stays K.
Every file is written through ``OutputDir.atomic_write`` (in the manifest); COLMAP's stereo
scripts (``stereo/``, ``run-colmap-*.sh``) are not kept.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from pipeline.errors import OutputError

from pipeline.log import get_logger, is_verbose

log = get_logger("export")


def write_undistorted(out, model_dir: str | Path, image_dir: str | Path, folder: str | Path | None = None
                      ) -> Path:
    """Undistort the COLMAP project (``model_dir``, ``image_dir``) into ``folder`` (default
    ``out.path / "undistorted"``) as the module docstring lays it out; ``out`` is the run's
    :class:`pipeline.layout.OutputDir`. Returns the folder."""
    import pycolmap

    folder = Path(folder) if folder is not None else out.path / "undistorted"
    out.open()
    tmp = Path(tempfile.mkdtemp(prefix="sfmcal-undistort-"))
    level = pycolmap.logging.minloglevel
    try:
        if not is_verbose():  # COLMAP's own progress lines only with --verbose
            pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
        try:
            pycolmap.undistort_images(str(tmp), str(model_dir), str(image_dir), output_type="COLMAP",
                                      copy_policy=pycolmap.FileCopyType.copy)
        except Exception as err:  # pycolmap raises plain RuntimeError/ValueError
            raise OutputError(f"COLMAP's undistorter failed on {model_dir}: {err}; run without --undistort") from err
        finally:
            pycolmap.logging.minloglevel = level
        files = {}
        for p in sorted((tmp / "images").rglob("*")):
            if p.is_file():
                files[folder / "images" / p.relative_to(tmp / "images")] = p
        for p in sorted((tmp / "sparse").iterdir()):
            if p.is_file():
                files[folder / "sparse" / "0" / p.name] = p
        if not any(k.parent.name == "0" for k in files):
            raise OutputError(f"COLMAP's undistorter wrote no model from {model_dir}; run without --undistort")
        for dst, src in files.items():
            with out.atomic_write(dst, "wb") as fh:
                fh.write(src.read_bytes())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = sum(1 for k in files if k.parent.name != "0")
    log.info(f"undistorted: {n} images and a PINHOLE model in {folder}")
    return folder
