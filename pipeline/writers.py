"""The file writers of the exports of a :class:`~pipeline.reconstruction.MetricReconstruction`
that other tools open (the export stage, :mod:`pipeline.export`, calls them; :mod:`pipeline.interop`,
:mod:`pipeline.mesh`, :mod:`pipeline.report` and :mod:`pipeline.scale` use them too, which is
why they live below the stage).

- :func:`write_sparse_ply` — the points with colours, binary little-endian PLY (open3d, trimesh,
  MeshLab, CloudCompare, Blender read it).
- :func:`write_cameras_ply` — one frustum per registered camera (apex at the centre, the image
  rectangle at a small depth), vertices coloured per camera, triangles and edges, so the poses can
  be seen beside the points.
- :func:`write_colmap_model` — the COLMAP model built as a ``pycolmap.Reconstruction``
  (:func:`colmap_reconstruction`) and written by pycolmap, binary or text
  (https://colmap.github.io/format.html); :func:`link_images` puts the input images beside it, so
  ``OUT/colmap`` is a COLMAP project (``images/``, ``sparse/0/``) that COLMAP, gaussian-splatting
  and nerfstudio open as it is.
- :func:`read_colmap_model` — K, names and poses of a COLMAP model (text or binary), back in this
  project's conventions.

Pixel convention. This project puts the pixel origin at the centre of the top-left pixel; COLMAP
puts it at the upper-left corner of that pixel (the centre of the top-left pixel is (0.5, 0.5)).
So every pixel coordinate written for COLMAP is ours + 0.5 (cx, cy and the 2D points), and
:func:`read_colmap_model` subtracts 0.5. Verified against pycolmap's own SIFT, which reports a
blob centred on pixel (i, j) at (i + 0.5, j + 0.5) (``tests/test_export.py``).

Every file is written atomically: to a temporary name in the same folder, then ``os.replace``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, ContextManager

import numpy as np

from pipeline.errors import InternalError, InputError, OutputError

from pipeline.layout import atomic_link, atomic_write
from pipeline.log import get_logger
from pipeline.reconstruction import MetricReconstruction

log = get_logger("export")

#: COLMAP's pixel origin is the corner of the top-left pixel, ours its centre: x_colmap = x + 0.5.
COLMAP_PIXEL_OFFSET = 0.5


# --------------------------------------------------------------------------- atomic writes
#: An opener: ``opener(path, "wb")`` is a context manager yielding a binary file that appears at
#: ``path`` only if the body completes (``pipeline.layout.atomic_write``, or
#: ``OutputDir.atomic_write`` so the file is recorded in the output folder's manifest).
Opener = Callable[[Path, str], ContextManager[IO[bytes]]]


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", opener: Opener | None = None
                ) -> Iterator[IO[bytes]]:
    """Open ``path`` for an all-or-nothing write through ``opener`` (default
    :func:`pipeline.layout.atomic_write`: a temporary name in the same folder, fsync, then
    ``os.replace``). If the body raises (KeyboardInterrupt included) the temporary file is removed
    and ``path`` is left as it was. OS errors become SfmcalError (exit 4)."""
    opener = atomic_write if opener is None else opener
    path = Path(path)
    try:
        with opener(path, mode) as fh:
            yield fh
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}; choose a writable output "
                          "folder with -o") from err


def _atomic_write_many(files: dict[Path, bytes], opener: Opener | None = None) -> None:
    """Write several files all or none: every body is written inside nested atomic writes, so a
    failure while writing any of them removes all the temporaries; the renames come last."""
    with contextlib.ExitStack() as stack:
        handles = [(stack.enter_context(atomic_open(path, "wb", opener)), data)
                   for path, data in files.items()]
        for fh, data in handles:
            fh.write(data)


# --------------------------------------------------------------------------- PLY
_PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "u4": "uint"}


def _ply_header(elements: list[tuple[str, int, np.dtype | None]], comment: str) -> bytes:
    """Header of a binary little-endian PLY; ``elements`` are (name, count, dtype) where a dtype
    of None means a face-like list ``uchar count, int indices``."""
    lines = ["ply", "format binary_little_endian 1.0", f"comment {comment}"]
    for name, count, dtype in elements:
        lines.append(f"element {name} {count}")
        if dtype is None:
            lines.append("property list uchar int vertex_indices")
        else:
            for field in dtype.names:
                lines.append(f"property {_PLY_TYPES[dtype[field].str[1:]]} {field}")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


_VERTEX_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
_TRI_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
_EDGE_DTYPE = np.dtype([("vertex1", "<i4"), ("vertex2", "<i4")])


def _vertex_records(xyz: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Structured PLY vertex records from (m, 3) float coordinates and (m, 3) uint8 colours."""
    rec = np.empty(len(xyz), dtype=_VERTEX_DTYPE)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return rec


def write_sparse_ply(path: str | os.PathLike, rec: MetricReconstruction,
                     opener: Opener | None = None) -> Path:
    """Write the points of ``rec`` with their colours as a binary little-endian PLY.

    Vertex properties: ``double x, y, z`` and ``uchar red, green, blue``; ``(m,)`` vertices, no
    faces. ``opener``: see :data:`Opener`. Returns the path written.
    """
    path = Path(path)
    header = _ply_header([("vertex", rec.n_points, _VERTEX_DTYPE)],
                         "sfmcal sparse metric reconstruction")
    with atomic_open(path, "wb", opener) as fh:
        fh.write(header)
        fh.write(_vertex_records(rec.points, rec.colors).tobytes())
    return path


def _camera_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct colours along a hue wheel (first camera red)."""
    h = np.arange(n) / max(n, 1)
    # HSV (h, 1, 1) -> RGB, vectorised.
    k = (np.array([5.0, 3.0, 1.0])[None, :] + 6.0 * h[:, None]) % 6.0
    rgb = 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.round(255 * rgb).astype(np.uint8)


def camera_frusta(rec: MetricReconstruction, scale: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frustum geometry of the registered cameras.

    Each camera gives 5 vertices: the centre (apex), then the image corners top-left, top-right,
    bottom-right, bottom-left (pixel corners ``(-0.5, -0.5)`` … ``(w - 0.5, h - 0.5)``)
    back-projected through ``K`` to depth ``scale`` (default 5 % of :meth:`scene_extent`).
    Distortion is ignored (it only bends the rectangle slightly).

    Returns
    -------
    vertices (5c, 3), colors (5c, 3) uint8, triangles (6c, 3) int (4 sides + the image plane),
    edges (8c, 2) int (4 from the apex + the rectangle), for c registered cameras.
    """
    if scale is None:
        scale = 0.05 * rec.scene_extent()
    w, h = rec.image_size
    corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0],
                        [w - 0.5, h - 0.5, 1.0], [-0.5, h - 0.5, 1.0]])
    rays = np.linalg.solve(rec.K, corners.T).T               # (4, 3), z = 1 in the camera
    cam_pts = np.concatenate([np.zeros((1, 3)), scale * rays], axis=0)  # (5, 3)
    idx = np.flatnonzero(rec.registered)
    R, t = rec.R[idx], rec.t[idx]
    # world = R^T (X_cam - t)
    verts = np.einsum("cji,ckj->cki", R, cam_pts[None, :, :] - t[:, None, :])
    c = len(idx)
    base = 5 * np.arange(c)[:, None, None]
    tri = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 3, 2], [1, 4, 3]])
    edges = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])
    colors = np.repeat(_camera_colors(c), 5, axis=0)
    return (verts.reshape(-1, 3), colors, (base + tri).reshape(-1, 3),
            (base + edges).reshape(-1, 2))


def write_cameras_ply(path: str | os.PathLike, rec: MetricReconstruction,
                      scale: float | None = None, opener: Opener | None = None) -> Path:
    """Write the frusta of the registered cameras (see :func:`camera_frusta`) as a binary PLY.

    Elements: ``vertex`` (5 per camera, double xyz + uchar rgb), ``face`` (6 triangles per camera),
    ``edge`` (8 per camera, for line-set readers such as ``open3d.io.read_line_set``).
    ``scale`` is the depth of the image rectangle in world units (default 5 % of the scene extent).
    """
    path = Path(path)
    verts, colors, tris, edges = camera_frusta(rec, scale)
    faces = np.empty(len(tris), dtype=_TRI_DTYPE)
    faces["n"] = 3
    faces["v"] = tris
    edge_rec = np.empty(len(edges), dtype=_EDGE_DTYPE)
    edge_rec["vertex1"], edge_rec["vertex2"] = edges[:, 0], edges[:, 1]
    header = _ply_header([("vertex", len(verts), _VERTEX_DTYPE), ("face", len(faces), None),
                          ("edge", len(edge_rec), _EDGE_DTYPE)], "sfmcal camera frusta")
    with atomic_open(path, "wb", opener) as fh:
        fh.write(header)
        fh.write(_vertex_records(verts, colors).tobytes())
        fh.write(faces.tobytes())
        fh.write(edge_rec.tobytes())
    return path


# --------------------------------------------------------------------------- COLMAP text
def colmap_camera(rec: MetricReconstruction) -> tuple[str, np.ndarray]:
    """The COLMAP camera model name and its parameters for ``rec.K``, ``rec.radial_k1``, ``rec.radial_k2``.

    PINHOLE (fx, fy, cx, cy) when k1 == k2 == 0; when fx == fy, SIMPLE_RADIAL (f, cx, cy, k) with k2 == 0
    and RADIAL (f, cx, cy, k1, k2) otherwise; when fx != fy, OPENCV (fx, fy, cx, cy, k1, k2, 0, 0) —
    the same polynomial u (1 + k1 r^2 + k2 r^4) (COLMAP's OpenCV model with p1 = p2 = 0). cx, cy get +0.5 (COLMAP's
    pixel origin). COLMAP has no skew: a non-zero ``K[0, 1]`` is dropped with a warning.
    """
    K = rec.K / rec.K[2, 2]
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    if abs(K[0, 1]) > 1e-9 * abs(fx):
        log.warning("COLMAP has no skew parameter: K[0, 1] = %.4g is dropped in colmap/cameras.txt",
                    K[0, 1])
    k1, k2 = rec.radial_k1, rec.radial_k2
    if k1 == 0.0 and k2 == 0.0:
        return "PINHOLE", np.array([fx, fy, cx, cy])
    if abs(fx - fy) <= 1e-12 * abs(fx):
        if k2 == 0.0:
            return "SIMPLE_RADIAL", np.array([fx, cx, cy, k1])
        return "RADIAL", np.array([fx, cx, cy, k1, k2])
    return "OPENCV", np.array([fx, fy, cx, cy, k1, k2, 0.0, 0.0])


def _check_name(name: str, text: bool = False) -> None:
    """Refuse a name the images/ folder cannot hold (a folder separator), or, in COLMAP's text
    format (``text``), one with white space (its reader ends the name at the first space). The
    binary model carries any other name."""
    if not name or "/" in name or "\\" in name or (text and any(ch.isspace() for ch in name)):
        raise InputError(f"image name {name!r} contains {'white space or ' if text else ''}a folder separator, "
                         f"which {'COLMAP text format and ' if text else ''}the images/ folder cannot hold; "
                         "rename the image file")


def colmap_reconstruction(rec: MetricReconstruction, points: bool = True, text: bool = False):
    """A ``pycolmap.Reconstruction`` of ``rec``: camera 1 (:func:`colmap_camera`), one image per
    REGISTERED image (IMAGE_ID = index + 1, its keypoints the observations in registered images, in
    the order of ``rec.obs_*``, + 0.5 for COLMAP's pixel origin), one point per point
    (POINT3D_ID = index + 1) with its colour and track; each point's error is its mean
    reprojection error as pycolmap computes it. ``points=False``: the camera and the posed images
    only (no keypoints, no points). ``text``: it is for COLMAP's text format (no white space in
    names, :func:`_check_name`)."""
    import pycolmap

    w, h = rec.image_size
    model, params = colmap_camera(rec)
    r = pycolmap.Reconstruction()
    r.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=int(w), height=int(h),
                                                  params=np.asarray(params, float), camera_id=1))
    keep = rec.registered[rec.obs_image]
    o_img, o_pt, o_xy = rec.obs_image[keep], rec.obs_point[keep], rec.obs_xy[keep] + COLMAP_PIXEL_OFFSET
    order = np.argsort(o_img, kind="stable")
    o_img, o_pt, o_xy = o_img[order], o_pt[order], o_xy[order]
    counts = np.bincount(o_img, minlength=rec.n_images)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    p2d_idx = np.arange(len(o_img)) - starts[o_img]
    for i in np.flatnonzero(rec.registered):
        _check_name(rec.image_names[i], text)
        kp = o_xy[starts[i]:starts[i] + counts[i]] if points else np.zeros((0, 2))
        im = pycolmap.Image(name=rec.image_names[i], keypoints=kp, camera_id=1, image_id=int(i) + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rec.R[i]), rec.t[i])
        r.add_image_with_trivial_frame(im, pose)
    if not points:
        return r
    by_pt = np.argsort(o_pt, kind="stable")
    pt_counts = np.bincount(o_pt, minlength=rec.n_points)
    pt_starts = np.concatenate([[0], np.cumsum(pt_counts)[:-1]]).astype(np.int64)
    track_img = (o_img[by_pt] + 1).tolist()
    track_idx = p2d_idx[by_pt].tolist()
    for j in range(rec.n_points):
        a, b = int(pt_starts[j]), int(pt_starts[j] + pt_counts[j])
        track = pycolmap.Track([pycolmap.TrackElement(track_img[k], track_idx[k]) for k in range(a, b)])
        pid = r.add_point3D(rec.points[j], track, rec.colors[j])
        if pid != j + 1:  # a fresh Reconstruction numbers its points 1, 2, ...
            raise InternalError(f"pycolmap numbered point {j} as {pid}; this is a bug, please report it")
    r.update_point_3d_errors()
    return r


def colmap_files(rec: MetricReconstruction, text: bool = False) -> dict[str, bytes]:
    """``{file name: bytes}`` of the COLMAP model of ``rec`` as pycolmap writes it: binary
    (``cameras.bin``, ``images.bin``, ``points3D.bin`` and, from COLMAP 3.12, ``rigs.bin``,
    ``frames.bin``) or, with ``text``, the same as ``.txt``."""
    import tempfile

    r = colmap_reconstruction(rec, text=text)
    with tempfile.TemporaryDirectory(prefix="sfmcal-colmap-") as tmp:
        (r.write_text if text else r.write_binary)(tmp)
        return {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}


def write_colmap_model(folder: str | os.PathLike, rec: MetricReconstruction, text: bool = False,
                       opener: Opener | None = None) -> Path:
    """Write the COLMAP model of ``rec`` (:func:`colmap_reconstruction`, through pycolmap) into
    ``folder`` (created if missing), binary or with ``text`` the text format, every file or none
    (see :func:`_atomic_write_many`). ``opener``: see :data:`Opener`. Returns the folder."""
    folder = Path(folder)
    _atomic_write_many({folder / name: data for name, data in colmap_files(rec, text).items()}, opener)
    return folder


def write_colmap_text(folder: str | os.PathLike, rec: MetricReconstruction,
                      opener: Opener | None = None) -> Path:
    """:func:`write_colmap_model` in COLMAP's text format (``cameras.txt``, ``images.txt``,
    ``points3D.txt``, ``rigs.txt``, ``frames.txt``)."""
    return write_colmap_model(folder, rec, text=True, opener=opener)


def link_images(folder: str | os.PathLike, names: list[str], source: str | os.PathLike, out=None
                ) -> tuple[Path, str]:
    """Make ``folder/<name>`` point at ``source/<name>`` for every name: a symbolic link (absolute
    target), or a copy where the file system refuses links, each made under a temporary name and
    renamed into place (:func:`pipeline.layout.atomic_link`). With ``out`` (a
    :class:`pipeline.layout.OutputDir`) through :meth:`~pipeline.layout.OutputDir.link`: recorded in
    its manifest, staged with the run's other products, and a file of that name that sfmcal did not
    write is refused (SfmcalError, exit 4). Returns (folder, "symlink" or "copy": the last link's)."""
    folder, source = Path(folder), Path(source).absolute()
    how = "symlink"
    for name in names:
        _check_name(name)
        src, dst = source / name, folder / name
        if not src.is_file():
            raise InputError(f"cannot link {dst}: the input image {src} is gone; rerun with the images in "
                             "place")
        if out is not None:
            how = out.link(dst, src)
            continue
        try:
            how = atomic_link(dst, src)
        except OSError as err:
            raise OutputError(f"cannot write {dst}: {err.strerror or err}; choose a writable output folder "
                              "with -o") from err
    return folder, how


def read_colmap_model(folder: str | os.PathLike
                      ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Read a COLMAP model (text or binary) with pycolmap, in this project's conventions. ``folder``
    holds the model files, or is a COLMAP project whose model is in ``sparse/0`` (``OUT/colmap``).

    Returns
    -------
    K (3, 3): the calibration matrix of the camera used by the most posed images, principal point
    moved to our pixel origin (−0.5); distortion parameters are not returned.
    names (n,): image names of the posed images, sorted.
    R (n, 3, 3), t (n, 3): world-to-camera poses in the order of ``names``.
    points (p, 3): the 3D points, by increasing POINT3D_ID.
    """
    import pycolmap

    folder = Path(folder)
    if (folder / "sparse" / "0").is_dir() and not any((folder / f"cameras{e}").exists() for e in (".bin", ".txt")):
        folder = folder / "sparse" / "0"  # a COLMAP project (OUT/colmap): its first model
    if not folder.is_dir():
        raise InputError(f"COLMAP model folder {folder} does not exist; give the folder that holds "
                         "cameras.txt/images.txt/points3D.txt (or the .bin files)")
    try:
        model = pycolmap.Reconstruction(str(folder))
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError
        raise InputError(f"cannot read the COLMAP model in {folder}: {err}; check that it holds "
                         "cameras, images and points3D in text or binary form") from err
    images = [im for im in model.images.values() if im.has_pose]
    if not images:
        raise InputError(f"the COLMAP model in {folder} has no posed images; give a model with "
                         "registered images")
    images.sort(key=lambda im: im.name)
    cam_ids = np.array([im.camera_id for im in images])
    ids, counts = np.unique(cam_ids, return_counts=True)
    K = np.array(model.cameras[int(ids[np.argmax(counts)])].calibration_matrix(), dtype=float)
    K[0, 2] -= COLMAP_PIXEL_OFFSET
    K[1, 2] -= COLMAP_PIXEL_OFFSET
    names = [im.name for im in images]
    R = np.array([np.asarray(im.cam_from_world().rotation.matrix()) for im in images])
    t = np.array([np.asarray(im.cam_from_world().translation) for im in images])
    pids = sorted(model.points3D.keys())
    points = (np.array([model.points3D[p].xyz for p in pids], dtype=float).reshape(-1, 3))
    return K, names, R, t, points
