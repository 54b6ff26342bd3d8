"""Ground-truth readers for benchmark datasets: one folder, one camera, known K (and poses).

A dataset is a folder holding ``images/`` and ground truth in one of these formats, detected in
this order (``../shared/datasets/README.md`` describes the first two):

``strecha``
    ``gt/<image name>.camera`` per image (Strecha et al. 2008): K (3 lines), radial distortion,
    R camera-to-world (3 lines), the centre C, ``width height``; ``P = K [Rᵀ | −Rᵀ C]``.
``middlebury``
    ``<name>_par.txt`` (in the folder or in ``images/``): a count, then per image
    ``name k11 … k33 r11 … r33 t1 t2 t3``; ``P = K [R | t]``.
``colmap``
    a COLMAP model (``cameras``/``images``/``points3D`` as ``.txt`` or ``.bin``) in
    ``sparse/0/``, ``sparse/``, ``colmap/`` or the folder itself, read with pycolmap. COLMAP puts
    the pixel origin at the upper-left *corner* of the top-left pixel, this project at its
    *centre*, so ``cx_ours = cx_colmap − 0.5`` (same for cy). Distortion parameters are dropped.
``K.txt``
    a 3×3 matrix (whitespace separated, ``#`` comments allowed): intrinsics only, no poses.

Every reader returns a :class:`GroundTruth` with one K shared by all views: if the files give
different K's (beyond a relative 1e-6 of ‖K‖) the folder is refused, as it is when the ground
truth does not fit the images (a size mismatch, a named image that is missing).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sfmcal.errors import SfmcalError
from pipeline.errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
K_AGREEMENT_RTOL = 1e-6  # relative to ‖K‖_F: all views of a dataset must share one K


@dataclass
class GroundTruth:
    """The ground truth of a dataset taken by one camera.

    Attributes
    ----------
    image_names:
        ``n`` file names (relative to ``images/``) of the views that have ground truth.
    image_size:
        ``(width, height)`` in pixels, shared by all images.
    K:
        ``(3, 3)`` upper triangular, ``K[2, 2] = 1``, pixel origin at the centre of the top-left
        pixel.
    R:
        ``(n, 3, 3)`` world-to-camera rotations (``x_cam = R x_world + t``), or ``None`` when
        the format has no poses (``K.txt``).
    t:
        ``(n, 3)`` translations, or ``None``.
    centers:
        ``(n, 3)`` camera centres ``C = −Rᵀ t`` in world coordinates, or ``None``.
    source:
        the detected format: ``"strecha"``, ``"middlebury"``, ``"colmap"`` or ``"K.txt"``.
    """

    image_names: list[str]
    image_size: tuple[int, int]
    K: np.ndarray
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    centers: np.ndarray | None = None
    source: str = ""
    path: Path | None = field(default=None, repr=False)

    @property
    def has_poses(self) -> bool:
        return self.R is not None

    def projection_matrices(self) -> np.ndarray:
        """``(n, 3, 4)`` camera matrices ``K [R | t]``; needs poses."""
        if self.R is None:
            raise InputError(f"the ground truth of {self.path} has no poses (K.txt); "
                             "give a dataset with camera poses")
        Rt = np.concatenate([self.R, self.t[:, :, None]], axis=2)
        return self.K[None] @ Rt


# --------------------------------------------------------------------------------------------
# helpers

def _fail(message: str) -> SfmcalError:
    return InputError(message)


def list_images(images_dir: Path) -> list[str]:
    """Sorted file names of the images (jpg/png/tif, any case) directly in ``images_dir``."""
    return sorted(p.name for p in Path(images_dir).iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of one image file, read from its header when PIL is available."""
    try:
        from PIL import Image  # header only: no decode
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except ImportError:  # pragma: no cover - PIL ships with matplotlib
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise _fail(f"cannot read image {path}; remove it or replace it by a readable file")
        return int(img.shape[1]), int(img.shape[0])
    except OSError:
        raise _fail(f"cannot read image {path}; remove it or replace it by a readable file")


def _shared_size(images_dir: Path, names: list[str]) -> tuple[int, int]:
    sizes = {n: _image_size(images_dir / n) for n in names}
    distinct = sorted(set(sizes.values()))
    if len(distinct) != 1:
        raise _fail(f"images in {images_dir} have different sizes {distinct}; "
                    "a dataset must come from one camera at one resolution")
    return distinct[0]


def _shared_K(Ks: np.ndarray, where: Path) -> np.ndarray:
    """The one K of ``Ks (n, 3, 3)``, normalised so ``K[2, 2] = 1``; refuse if they differ."""
    Ks = Ks / Ks[:, 2:3, 2:3]
    K = Ks[0]
    spread = np.linalg.norm(Ks - K[None], axis=(1, 2)).max()
    if spread > K_AGREEMENT_RTOL * np.linalg.norm(K):
        raise _fail(f"the ground truth in {where} has different K's for different views "
                    f"(spread {spread:.3g}); a dataset must come from one camera with fixed K")
    if abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 1e-9 * np.linalg.norm(K):
        raise _fail(f"the K in {where} is not upper triangular; check the file format")
    return K.copy()


def _check_names(names: list[str], images_dir: Path, where: Path) -> None:
    present = set(list_images(images_dir))
    missing = [n for n in names if n not in present]
    if missing:
        raise _fail(f"ground truth in {where} names images missing from {images_dir}: "
                    f"{', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}")


def _check_pp_inside(K: np.ndarray, size: tuple[int, int], where: Path) -> None:
    w, h = size
    if not (0 <= K[0, 2] <= w - 1 and 0 <= K[1, 2] <= h - 1):
        raise _fail(f"the principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) in {where} lies outside "
                    f"the {w}x{h} images; the ground truth is for another image size")


def _finish(names, images_dir, K, R, t, source, where, centers=None) -> GroundTruth:
    """Check the names and sizes against the images; ``centers`` default to ``−Rᵀ t``."""
    _check_names(names, images_dir, where)
    size = _shared_size(images_dir, names if names else list_images(images_dir))
    _check_pp_inside(K, size, where)
    if R is not None:
        R = np.asarray(R, dtype=float)
        t = np.asarray(t, dtype=float)
        if centers is None:
            centers = -np.einsum("nji,nj->ni", R, t)
    return GroundTruth(list(names), size, K, R, t, centers, source, Path(where))


# --------------------------------------------------------------------------------------------
# readers

def read_strecha(dataset_dir: Path) -> GroundTruth:
    """Strecha ``gt/*.camera`` files: ``P = K [Rᵀ | −Rᵀ C]`` with R camera-to-world.

    Each file holds 26 numbers: K (9), radial distortion (3), R camera-to-world (9), the centre
    C (3), ``width height`` (2). Returned R is world-to-camera (the transpose), ``t = −Rᵀ C``.
    """
    dataset_dir = Path(dataset_dir)
    gt_dir, images_dir = dataset_dir / "gt", dataset_dir / "images"
    files = sorted(gt_dir.glob("*.camera"))
    if not files:
        raise _fail(f"no .camera files in {gt_dir}")
    values = []
    for f in files:
        try:
            v = np.array(f.read_text().split(), dtype=float)
        except ValueError:
            raise _fail(f"{f} is not a Strecha .camera file (lines of numbers expected)")
        if v.size != 26:
            raise _fail(f"{f} has {v.size} numbers, a Strecha .camera file has 26")
        values.append(v)
    v = np.stack(values)                                  # (n, 26)
    names = [f.name[: -len(".camera")] for f in files]
    K = _shared_K(v[:, 0:9].reshape(-1, 3, 3), gt_dir)
    if np.abs(v[:, 9:12]).max() > 0:
        # radial distortion is not modelled by the comparison; say so rather than ignore it
        raise _fail(f"{gt_dir} gives non-zero radial distortion; undistort the images first")
    R_c2w = v[:, 12:21].reshape(-1, 3, 3)
    C = v[:, 21:24]
    R = np.transpose(R_c2w, (0, 2, 1))
    t = -np.einsum("nij,nj->ni", R, C)
    file_sizes = {(int(a), int(b)) for a, b in v[:, 24:26]}
    # the files' R are rounded to 6 digits (not exactly orthonormal): keep C as given
    gt = _finish(names, images_dir, K, R, t, "strecha", gt_dir, centers=C.copy())
    if file_sizes != {gt.image_size}:
        raise _fail(f"the .camera files in {gt_dir} are for images of size {sorted(file_sizes)}, "
                    f"but the images are {gt.image_size[0]}x{gt.image_size[1]}; "
                    "rescale K or use the matching images")
    return gt


def _find_middlebury(dataset_dir: Path) -> Path | None:
    hits = sorted(dataset_dir.glob("*_par.txt")) + sorted((dataset_dir / "images").glob("*_par.txt"))
    return hits[0] if hits else None


def read_middlebury(par_file: Path, images_dir: Path) -> GroundTruth:
    """Middlebury ``*_par.txt``: a count, then ``name k11 … k33 r11 … r33 t1 t2 t3`` per line.

    Projection ``P = K [R | t]`` (R world-to-camera). The Middlebury README puts the origin at the
    top-left of the image without saying corner or centre; the values are taken as given (the
    difference, half a pixel, is far below the accuracy of any method compared here).
    """
    par_file = Path(par_file)
    lines = [ln.split() for ln in par_file.read_text().splitlines() if ln.strip()]
    try:
        count = int(lines[0][0])
        rows = lines[1:]
        names = [r[0] for r in rows]
        nums = np.array([r[1:] for r in rows], dtype=float)
    except (IndexError, ValueError):
        raise _fail(f"{par_file} is not a Middlebury _par.txt file (a count, then 'name' + 21 numbers per line)")
    if nums.ndim != 2 or nums.shape[1] != 21 or len(rows) != count:
        raise _fail(f"{par_file}: expected {count if lines else '?'} lines of 'name' + 21 numbers")
    K = _shared_K(nums[:, 0:9].reshape(-1, 3, 3), par_file)
    R = nums[:, 9:18].reshape(-1, 3, 3)
    t = nums[:, 18:21]
    return _finish(names, Path(images_dir), K, R, t, "middlebury", par_file)


def _find_colmap(dataset_dir: Path) -> Path | None:
    for cand in (dataset_dir / "sparse" / "0", dataset_dir / "sparse", dataset_dir / "colmap",
                 dataset_dir):
        if all((cand / f"{n}.txt").is_file() or (cand / f"{n}.bin").is_file()
               for n in ("cameras", "images", "points3D")):
            return cand
    return None


def read_colmap(model_dir: Path, images_dir: Path) -> GroundTruth:
    """A COLMAP model read with pycolmap; K converted to this project's pixel convention.

    Only registered images (those with a pose) are returned. ``cx_ours = cx_colmap − 0.5``.
    """
    import pycolmap

    model_dir = Path(model_dir)
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as err:  # pycolmap raises bare RuntimeErrors / ValueErrors
        raise _fail(f"cannot read the COLMAP model in {model_dir} ({err}); check the files")
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise _fail(f"the COLMAP model in {model_dir} has no registered images")
    Ks, R, t, cam_sizes = [], [], [], set()
    for im in images:
        cam = rec.cameras[im.camera_id]
        Ks.append(colmap_K_to_ours(cam.calibration_matrix()))
        cam_sizes.add((int(cam.width), int(cam.height)))
        pose = im.cam_from_world()
        R.append(pose.rotation.matrix())
        t.append(np.asarray(pose.translation))
    K = _shared_K(np.stack(Ks), model_dir)
    names = [im.name for im in images]
    gt = _finish(names, Path(images_dir), K, np.stack(R), np.stack(t), "colmap", model_dir)
    if cam_sizes != {gt.image_size}:
        raise _fail(f"the COLMAP cameras in {model_dir} are for size {sorted(cam_sizes)}, but "
                    f"the images are {gt.image_size[0]}x{gt.image_size[1]}")
    return gt


def colmap_K_to_ours(K_colmap: np.ndarray) -> np.ndarray:
    """``(3, 3)`` COLMAP K (origin at the top-left pixel's corner) → ours (its centre)."""
    K = np.array(K_colmap, dtype=float)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def read_K_txt(k_file: Path, images_dir: Path) -> GroundTruth:
    """``K.txt``: a 3×3 matrix; intrinsics only (R, t, centers are ``None``)."""
    k_file = Path(k_file)
    try:
        K = np.loadtxt(k_file, comments="#", dtype=float)
    except ValueError:
        raise _fail(f"{k_file} must hold a 3x3 matrix of numbers")
    if K.shape != (3, 3):
        raise _fail(f"{k_file} must hold a 3x3 matrix, it holds {K.size} numbers")
    K = _shared_K(K[None], k_file)
    names = list_images(Path(images_dir))
    if not names:
        raise _fail(f"no images in {images_dir}")
    return _finish(names, Path(images_dir), K, None, None, "K.txt", k_file)


def load_ground_truth(dataset_dir: str | Path) -> GroundTruth:
    """Detect the ground-truth format of ``dataset_dir`` and read it.

    ``dataset_dir`` holds ``images/`` plus one of: ``gt/*.camera`` (Strecha), ``*_par.txt``
    (Middlebury), a COLMAP model, ``K.txt``. Raises :class:`SfmcalError` (exit code
    ``EXIT_INPUT``) when the folder or ``images/`` is missing, no format is recognised, or the
    ground truth does not fit the images.
    """
    d = Path(dataset_dir)
    if not d.is_dir():
        raise _fail(f"dataset folder {d} does not exist; give a folder with images/ and ground truth")
    images_dir = d / "images"
    if not images_dir.is_dir():
        raise _fail(f"{d} has no images/ folder; put the dataset's images in {images_dir}")
    if (d / "gt").is_dir() and any((d / "gt").glob("*.camera")):
        return read_strecha(d)
    par = _find_middlebury(d)
    if par is not None:
        return read_middlebury(par, images_dir)
    model = _find_colmap(d)
    if model is not None:
        return read_colmap(model, images_dir)
    if (d / "K.txt").is_file():
        return read_K_txt(d / "K.txt", images_dir)
    raise _fail(f"no ground truth recognised in {d}: add gt/*.camera (Strecha), *_par.txt "
                "(Middlebury), a COLMAP model (sparse/0/) or K.txt")


def main(argv: list[str] | None = None) -> None:
    """``python -m pipeline.datasets DATASET…``: print what was read."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("datasets", nargs="+")
    args = ap.parse_args(argv)
    np.set_printoptions(precision=4, suppress=True)
    for ds in args.datasets:
        gt = load_ground_truth(ds)
        print(f"{ds}: {gt.source}, {len(gt.image_names)} views, {gt.image_size[0]}x{gt.image_size[1]}")
        print(gt.K)


if __name__ == "__main__":
    main()
