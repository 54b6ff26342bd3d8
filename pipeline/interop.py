"""Camera files for the tools after sfmcal: nerfstudio's ``transforms.json`` and OpenCV's ``camera.yaml``.

``transforms.json`` (nerfstudio's data format, https://docs.nerf.studio/quickstart/data_conventions.html):
one camera for every frame at the top level — ``w``, ``h``, ``fl_x``, ``fl_y``, ``cx``, ``cy``,
``camera_model`` ("PINHOLE", or "OPENCV" with ``k1``, ``k2``, ``p1 = p2 = 0`` when a radial model
was chosen) — and ``frames``, each with ``file_path`` (relative to the folder of the file, i.e. OUT:
``colmap/images/<name>``, the links of the COLMAP project) and ``transform_matrix``, the 4×4
camera-to-world matrix in the OpenGL/Blender camera convention (x right, y up, looking down −z):
``[Rᵀ | −Rᵀ t]`` with its y and z columns negated. The world frame is the one of every other export
(sparse.ply, the COLMAP model): ``applied_transform`` is the identity and ``ply_file_path`` names
``sparse.ply`` (nerfstudio's splatfacto starts from it). cx, cy are ours + 0.5, as nerfstudio's own
COLMAP converter writes COLMAP's (its rays leave pixel (i, j) at (i + 0.5, j + 0.5)).

``camera.yaml`` (OpenCV ``cv::FileStorage``, the format of OpenCV's calibration sample):
``image_width``, ``image_height``, ``camera_matrix`` (3×3, K as it is: OpenCV, like this project,
puts integer pixel coordinates at pixel centres), ``distortion_coefficients`` (1×5, OpenCV's order
k1, k2, p1, p2, k3 — here (k1, k2, 0, 0, 0): the model u_d = u (1 + k1 r² + k2 r⁴) is OpenCV's with
no tangential or r⁶ term), ``avg_reprojection_error`` (RMS px) and ``camera_model``. The file is
written by ``cv2.FileStorage`` and headed ``%YAML:1.0`` as OpenCV 3/4 write it (OpenCV 5 reads it too).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from pipeline.writers import COLMAP_PIXEL_OFFSET, Opener, atomic_open
from pipeline.log import get_logger
from pipeline.reconstruction import MetricReconstruction

log = get_logger("export")

#: the camera-axis flip from OpenCV/COLMAP (y down, looking down +z) to OpenGL (y up, looking down -z)
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])


def camera_to_world_opengl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) nerfstudio ``transform_matrix`` of a world-to-camera pose ``X_cam = R X + t``."""
    M = np.eye(4)
    M[:3, :3] = R.T @ OPENCV_TO_OPENGL
    M[:3, 3] = -R.T @ t
    return M


def world_to_camera_from_opengl(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`camera_to_world_opengl`: ``(R (3, 3), t (3,))`` from a (4, 4) matrix."""
    M = np.asarray(M, float)
    R = (M[:3, :3] @ OPENCV_TO_OPENGL).T
    return R, -R @ M[:3, 3]


def transforms_document(rec: MetricReconstruction, image_folder: str = "colmap/images",
                        ply_file_path: str | None = "sparse.ply") -> dict:
    """nerfstudio's transforms.json of ``rec`` (module docstring); frames of the registered images
    in their order, ``file_path`` = ``image_folder/<name>``."""
    K = rec.K / rec.K[2, 2]
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
        log.warning("nerfstudio's camera has no skew: K[0, 1] = %.4g is dropped in transforms.json", K[0, 1])
    w, h = rec.image_size
    doc: dict = {"w": int(w), "h": int(h), "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
                 "cx": float(K[0, 2] + COLMAP_PIXEL_OFFSET), "cy": float(K[1, 2] + COLMAP_PIXEL_OFFSET)}
    if rec.radial_k1 != 0.0 or rec.radial_k2 != 0.0:
        doc.update(camera_model="OPENCV", k1=float(rec.radial_k1), k2=float(rec.radial_k2), p1=0.0, p2=0.0)
    else:
        doc["camera_model"] = "PINHOLE"
    doc["frames"] = [{"file_path": f"{image_folder}/{rec.image_names[i]}",
                      "transform_matrix": camera_to_world_opengl(rec.R[i], rec.t[i]).tolist(),
                      "colmap_im_id": int(i) + 1}
                     for i in np.flatnonzero(rec.registered)]
    doc["applied_transform"] = np.eye(4)[:3].tolist()
    if ply_file_path:
        doc["ply_file_path"] = ply_file_path
    return doc


def write_transforms_json(path: str | os.PathLike, rec: MetricReconstruction, opener: Opener | None = None,
                          **kw) -> Path:
    """Write :func:`transforms_document` to ``path`` atomically. Returns the path."""
    path = Path(path)
    with atomic_open(path, "wb", opener) as fh:
        fh.write((json.dumps(transforms_document(rec, **kw), indent=2) + "\n").encode("utf-8"))
    return path


def opencv_distortion(rec: MetricReconstruction) -> np.ndarray:
    """(5,) OpenCV distortion coefficients (k1, k2, p1, p2, k3) of ``rec``'s lens model."""
    return np.array([rec.radial_k1, rec.radial_k2, 0.0, 0.0, 0.0])


def camera_yaml(rec: MetricReconstruction) -> str:
    """The text of camera.yaml (module docstring), written by ``cv2.FileStorage`` itself."""
    import cv2

    fs = cv2.FileStorage("camera.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    w, h = rec.image_size
    fs.write("image_width", int(w))
    fs.write("image_height", int(h))
    fs.write("camera_model", str(rec.camera_model))
    fs.write("camera_matrix", np.asarray(rec.K / rec.K[2, 2], np.float64))
    fs.write("distortion_coefficients", opencv_distortion(rec).reshape(1, 5))
    err = rec.reprojection_errors()
    if len(err):
        fs.write("avg_reprojection_error", float(np.sqrt(np.mean(err ** 2))))
    text = fs.releaseAndGetString()
    # OpenCV 5 heads the file "%YAML 1.2"; OpenCV 3 and 4 (most installs, ROS) write and expect "%YAML:1.0",
    # and every version reads that one
    first, _, rest = text.partition("\n")
    return ("%YAML:1.0\n" + rest) if first.startswith("%YAML") else text


def write_camera_yaml(path: str | os.PathLike, rec: MetricReconstruction, opener: Opener | None = None) -> Path:
    """Write :func:`camera_yaml` to ``path`` atomically. Returns the path."""
    path = Path(path)
    with atomic_open(path, "wb", opener) as fh:
        fh.write(camera_yaml(rec).encode("utf-8"))
    return path
