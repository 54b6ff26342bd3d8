"""Exports of a :class:`~pipeline.reconstruction.MetricReconstruction` that other tools open.

- :func:`write_sparse_ply` — the points with colours, binary little-endian PLY (open3d, trimesh,
  MeshLab, CloudCompare, Blender read it).
- :func:`write_cameras_ply` — one frustum per registered camera (apex at the centre, the image
  rectangle at a small depth), vertices coloured per camera, triangles and edges, so the poses can
  be seen beside the points.
- :func:`write_colmap_text` — ``cameras.txt``, ``images.txt``, ``points3D.txt`` in COLMAP's text
  format (https://colmap.github.io/format.html), loadable by ``pycolmap.Reconstruction(folder)``
  and so by COLMAP's dense stereo, NeRF and Gaussian-splatting tools.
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
from scipy.spatial.transform import Rotation

from sfmcal.errors import EXIT_INPUT, EXIT_INTERNAL, EXIT_OUTPUT, SfmcalError

from pipeline.layout import atomic_write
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
        raise SfmcalError(f"cannot write {path}: {err.strerror or err}; choose a writable output "
                          "folder with -o", EXIT_OUTPUT) from err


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
    k1, k2 = rec.radial_k1, getattr(rec, "radial_k2", 0.0)
    if k1 == 0.0 and k2 == 0.0:
        return "PINHOLE", np.array([fx, fy, cx, cy])
    if abs(fx - fy) <= 1e-12 * abs(fx):
        if k2 == 0.0:
            return "SIMPLE_RADIAL", np.array([fx, cx, cy, k1])
        return "RADIAL", np.array([fx, cx, cy, k1, k2])
    return "OPENCV", np.array([fx, fy, cx, cy, k1, k2, 0.0, 0.0])


def _quaternions_wxyz(R: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (qw, qx, qy, qz), qw >= 0, of (n, 3, 3) rotations (Hamilton, as
    COLMAP)."""
    q = Rotation.from_matrix(R).as_quat()          # scipy: (x, y, z, w)
    q = q[:, [3, 0, 1, 2]]
    q[q[:, 0] < 0] *= -1.0
    return q


def _check_name(name: str) -> None:
    if not name or any(ch.isspace() for ch in name):
        raise SfmcalError(f"image name {name!r} contains white space, which COLMAP's text format "
                          "cannot hold; rename the image file", EXIT_INPUT)


def _format_records(head_fmt: str, heads: list, item_fmt: str, sep: str, items: list,
                    counts: np.ndarray) -> str:
    """Format r records of one text file in a single ``%`` operation (C speed, no per-value
    Python formatting): record j is ``head_fmt % heads[:, j]`` followed by ``counts[j]`` items
    ``item_fmt % items[:, l]`` joined by ``sep``; records end with a newline.

    heads: list of h columns, each (r,); items: list of k columns, each (L,), sorted by record;
    counts: (r,) items per record, summing to L.
    """
    counts = np.asarray(counts, dtype=np.int64)
    r, h, k = len(counts), len(heads), len(items)
    if r == 0:
        return ""
    L = int(counts.sum())
    before = np.cumsum(counts) - counts                       # items before record j
    start = h * np.arange(r) + k * before                     # first value of record j
    vals = np.empty(h * r + k * L, dtype=object)
    for c, col in enumerate(heads):
        vals[start + c] = list(col.tolist() if isinstance(col, np.ndarray) else col)
    rec_of = np.repeat(np.arange(r), counts)
    pos = start[rec_of] + h + k * (np.arange(L) - before[rec_of])
    for c, col in enumerate(items):
        vals[pos + c] = np.asarray(col).tolist()
    fmts = [head_fmt + sep.join([item_fmt] * c) for c in counts.tolist()]
    return ("\n".join(fmts) + "\n") % tuple(vals)


def colmap_text(rec: MetricReconstruction) -> dict[str, str]:
    """The three files of COLMAP's text format as strings: ``{"cameras.txt": …, "images.txt": …,
    "points3D.txt": …}``. IMAGE_ID = index + 1 (registered images only), POINT3D_ID = index + 1,
    CAMERA_ID = 1. Observations in unregistered images are left out."""
    w, h = rec.image_size
    model, params = colmap_camera(rec)
    cameras = ("# Camera list with one line of data per camera:\n"
               "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
               "# Number of cameras: 1\n"
               f"1 {model} {w} {h} " + " ".join(f"{p:.17g}" for p in params) + "\n")

    reg = rec.registered
    keep = reg[rec.obs_image]
    o_img, o_pt, o_xy = rec.obs_image[keep], rec.obs_point[keep], rec.obs_xy[keep]
    # Order observations by image (stable, so each image keeps the given order): POINT2D_IDX.
    order = np.argsort(o_img, kind="stable")
    o_img, o_pt, o_xy = o_img[order], o_pt[order], o_xy[order] + COLMAP_PIXEL_OFFSET
    n = rec.n_images
    counts = np.bincount(o_img, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    p2d_idx = np.arange(len(o_img)) - starts[o_img]

    q = _quaternions_wxyz(rec.R) if n else np.zeros((0, 4))
    ids = np.flatnonzero(reg)
    for i in ids:
        _check_name(rec.image_names[i])
    mean_obs = len(o_img) / max(len(ids), 1)
    header = ("# Image list with two lines of data per image:\n"
              "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
              "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
              f"# Number of images: {len(ids)}, mean observations per image: {mean_obs:.6g}\n")
    images = header + _format_records(
        "%d" + " %.17g" * 7 + " 1 %s\n",
        [ids + 1, *q[ids].T, *rec.t[ids].T, [rec.image_names[i] for i in ids]],
        "%.10f %.10f %d", " ", [o_xy[:, 0], o_xy[:, 1], o_pt + 1], counts[ids])

    # points3D: track = (IMAGE_ID, POINT2D_IDX) pairs, grouped per point.
    err = _point_errors(rec, keep)
    by_pt = np.argsort(o_pt, kind="stable")
    pt_counts = np.bincount(o_pt, minlength=rec.n_points)
    mean_track = len(o_img) / max(rec.n_points, 1)
    header = ("# 3D point list with one line of data per point:\n"
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
              f"# Number of points: {rec.n_points}, mean track length: {mean_track:.6g}\n")
    points3d = header + _format_records(
        "%d %.17g %.17g %.17g %d %d %d %.10g",
        [np.arange(1, rec.n_points + 1), *rec.points.T, *rec.colors.T.astype(np.int64), err],
        " %d %d", "", [o_img[by_pt] + 1, p2d_idx[by_pt]], pt_counts)
    return {"cameras.txt": cameras, "images.txt": images, "points3D.txt": points3d}


def _point_errors(rec: MetricReconstruction, keep: np.ndarray) -> np.ndarray:
    """(m,) mean reprojection error (px) per point over the kept observations; 0 where none."""
    if len(rec.obs_point) == 0:
        return np.zeros(rec.n_points)
    e = rec.reprojection_errors()[keep]
    p = rec.obs_point[keep]
    tot = np.bincount(p, weights=e, minlength=rec.n_points)
    cnt = np.bincount(p, minlength=rec.n_points)
    out = np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0)
    return np.nan_to_num(out, nan=0.0)


def write_colmap_text(folder: str | os.PathLike, rec: MetricReconstruction,
                      opener: Opener | None = None) -> Path:
    """Write ``cameras.txt``, ``images.txt``, ``points3D.txt`` (COLMAP's text format) into
    ``folder`` (created if missing), all three or none (see :func:`_atomic_write_many`).
    ``opener``: see :data:`Opener`. Returns the folder."""
    folder = Path(folder)
    files = colmap_text(rec)
    _atomic_write_many({folder / name: text.encode("utf-8") for name, text in files.items()},
                       opener)
    return folder


def read_colmap_model(folder: str | os.PathLike
                      ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Read a COLMAP model (text or binary) with pycolmap, in this project's conventions.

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
    if not folder.is_dir():
        raise SfmcalError(f"COLMAP model folder {folder} does not exist; give the folder that holds "
                          "cameras.txt/images.txt/points3D.txt (or the .bin files)", EXIT_INPUT)
    try:
        model = pycolmap.Reconstruction(str(folder))
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError
        raise SfmcalError(f"cannot read the COLMAP model in {folder}: {err}; check that it holds "
                          "cameras, images and points3D in text or binary form", EXIT_INPUT) from err
    images = [im for im in model.images.values() if im.has_pose]
    if not images:
        raise SfmcalError(f"the COLMAP model in {folder} has no posed images; give a model with "
                          "registered images", EXIT_INPUT)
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


# --------------------------------------------------------------------------- the export stage
def write_exports(out, rec: MetricReconstruction, mesh: str = "poisson") -> dict[str, str]:
    """Write every 3D product of a run into the output folder ``out`` (a
    :class:`pipeline.layout.OutputDir`; each file recorded in its manifest):
    ``sparse.ply``, ``cameras.ply``, ``colmap/{cameras,images,points3D}.txt`` and, unless
    ``mesh == "none"``, ``mesh.ply`` + ``mesh.obj``. A mesh that cannot be built (too few points)
    is skipped with a warning — the other products are still worth having.

    Returns ``{product: path relative to out}`` of what was written. ``calibration.json`` and
    ``report.html`` are not written here.
    """
    from pipeline.mesh import build_mesh, write_mesh

    opener = out.atomic_write
    written = {
        "sparse_ply": write_sparse_ply(out.sparse_ply, rec, opener=opener),
        "cameras_ply": write_cameras_ply(out.cameras_ply, rec, opener=opener),
        "colmap": write_colmap_text(out.colmap_dir, rec, opener=opener),
    }
    if mesh != "none":
        try:
            m = build_mesh(rec, mesh)
        except SfmcalError as err:
            log.warning(f"no mesh written: {err}")
        else:
            write_mesh(out.mesh_ply, out.mesh_obj, m, opener=opener)
            written["mesh_ply"], written["mesh_obj"] = out.mesh_ply, out.mesh_obj
    log.info(f"export: {rec.n_points} points, {int(rec.registered.sum())} cameras"
             + (", mesh" if "mesh_ply" in written else "") + f" in {out.path}")
    return {k: Path(v).relative_to(out.path).as_posix() for k, v in written.items()}


def stage(ctx) -> None:
    """The ``export`` stage of :mod:`pipeline.run`: reads ``ctx.metric`` (a
    :class:`MetricReconstruction`, or an object with a ``.reconstruction`` one) and
    ``ctx.config.mesh``; fills ``ctx.exports`` and ``ctx.summary["exports"]``."""
    rec = ctx.metric if isinstance(ctx.metric, MetricReconstruction) else \
        getattr(ctx.metric, "reconstruction", None)
    if not isinstance(rec, MetricReconstruction):
        raise SfmcalError("the export stage found no metric reconstruction (ctx.metric); this is a "
                          "bug, please report it", EXIT_INTERNAL)
    ctx.exports = write_exports(ctx.out, rec, getattr(ctx.config, "mesh", "poisson"))
    ctx.summary["exports"] = dict(ctx.exports)
