"""The metric reconstruction: the one object the metric stage hands to the exports.

A :class:`MetricReconstruction` holds one camera (shared K, optional radial k1, k2), one pose per
image, the 3D points with their colours, and the 2D observations as flat arrays. It is plain
data: the exports (:mod:`pipeline.export`, :mod:`pipeline.mesh`) and the report read it; the
metric stage builds it.

Camera model (the projection every consumer of this object must use, see :meth:`project`)::

    X_cam = R_i @ X + t_i                      # world -> camera i (R_i world-to-camera)
    u = X_cam[:2] / X_cam[2]                   # normalised image coordinates
    u_d = u * (1 + k1 |u|^2 + k2 |u|^4)        # radial terms on the normalised coordinates (HZ §7.4)
    x = K @ [u_d, 1]                           # pixels, origin at the CENTRE of the top-left pixel

This is COLMAP's SIMPLE_RADIAL / RADIAL / OPENCV(p1=p2=0) distortion when skew is 0, so the COLMAP
export is exact. Pixel coordinates are in the ORIGINAL image size (the images as given, not the
downscaled copies the features were found on).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import InternalError


@dataclass
class MetricReconstruction:
    """A bundle-adjusted metric reconstruction from one camera.

    Attributes
    ----------
    image_names: list[str], (n,)
        File names of the images, in the order of the pose arrays.
    image_size: tuple[int, int]
        ``(width, height)`` of the original images, pixels.
    K: (3, 3)
        Final (bundle-adjusted) calibration, upper triangular, ``K[2, 2] = 1``.
    K_self_calibration: (3, 3) or None
        K from the self-calibration alone, before bundle adjustment.
    R: (n, 3, 3)
        World-to-camera rotations.
    t: (n, 3)
        World-to-camera translations (``X_cam = R X + t``).
    registered: (n,) bool
        Which images have a valid pose; poses of unregistered images are ignored.
    points: (m, 3)
        3D points, world frame.
    colors: (m, 3) uint8
        RGB colour of each point.
    obs_point: (L,) int
        Index into ``points`` of each observation.
    obs_image: (L,) int
        Index into ``image_names`` of each observation.
    obs_xy: (L, 2) float
        Observed pixel position, original image size, origin at the centre of the top-left pixel.
    radial_k1: float
        The first radial distortion coefficient on normalised coordinates (see module docstring).
    radial_k2: float
        The second (the r^4 term); 0 unless the camera model is radial2.
    camera_model: str
        "pinhole", "radial" or "radial2" (:mod:`pipeline.distortion`).
    """

    image_names: list[str]
    image_size: tuple[int, int]
    K: np.ndarray
    K_self_calibration: np.ndarray | None
    R: np.ndarray
    t: np.ndarray
    registered: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    obs_point: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    obs_image: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    obs_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    radial_k1: float = 0.0
    radial_k2: float = 0.0
    camera_model: str = "pinhole"

    def __post_init__(self) -> None:
        self.image_names = [str(s) for s in self.image_names]
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        if self.K_self_calibration is not None:
            self.K_self_calibration = np.asarray(self.K_self_calibration, dtype=float).reshape(3, 3)
        n = len(self.image_names)
        self.R = np.asarray(self.R, dtype=float).reshape(n, 3, 3)
        self.t = np.asarray(self.t, dtype=float).reshape(n, 3)
        self.registered = np.asarray(self.registered, dtype=bool).reshape(n)
        self.points = np.asarray(self.points, dtype=float).reshape(-1, 3)
        m = len(self.points)
        colors = np.asarray(self.colors)
        if colors.size == 0 and m:
            colors = np.full((m, 3), 200, dtype=np.uint8)
        self.colors = np.clip(colors, 0, 255).astype(np.uint8).reshape(m, 3)
        self.obs_point = np.asarray(self.obs_point, dtype=np.int64).reshape(-1)
        self.obs_image = np.asarray(self.obs_image, dtype=np.int64).reshape(-1)
        self.obs_xy = np.asarray(self.obs_xy, dtype=float).reshape(-1, 2)
        self.radial_k1 = float(self.radial_k1)
        self.radial_k2 = float(self.radial_k2)
        L = len(self.obs_point)
        if len(self.obs_image) != L or len(self.obs_xy) != L:
            raise InternalError(
                f"reconstruction observations disagree in length ({L}, {len(self.obs_image)}, "
                f"{len(self.obs_xy)}): this is a bug, please report it")
        if L and (self.obs_point.min() < 0 or self.obs_point.max() >= m
                  or self.obs_image.min() < 0 or self.obs_image.max() >= n):
            raise InternalError("reconstruction observation indices out of range: this is a bug, "
                                "please report it")

    # ------------------------------------------------------------------ sizes
    @property
    def n_images(self) -> int:
        return len(self.image_names)

    @property
    def n_points(self) -> int:
        return len(self.points)

    # ---------------------------------------------------------------- geometry
    def camera_matrices(self) -> np.ndarray:
        """``K [R_i | t_i]`` of every image (distortion not included), shape ``(n, 3, 4)``."""
        Rt = np.concatenate([self.R, self.t[:, :, None]], axis=2)
        return self.K @ Rt

    def centers(self) -> np.ndarray:
        """Camera centres ``C_i = -R_iᵀ t_i`` in the world frame, shape ``(n, 3)``."""
        return -np.einsum("nji,nj->ni", self.R, self.t)

    def project(self, points: np.ndarray, image_index: np.ndarray) -> np.ndarray:
        """Project points into images with the model of the module docstring.

        Parameters
        ----------
        points: (L, 3) world points.
        image_index: (L,) int, the image of each point.

        Returns
        -------
        (L, 2) pixel coordinates (origin at the centre of the top-left pixel); NaN where the point
        is not in front of the camera (depth <= 0).
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        idx = np.asarray(image_index, dtype=np.int64).reshape(-1)
        Xc = np.einsum("lij,lj->li", self.R[idx], points) + self.t[idx]
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = Xc[:, :2] / z[:, None]
        r2 = np.sum(u * u, axis=1)
        u = u * (1.0 + self.radial_k1 * r2 + self.radial_k2 * r2 * r2)[:, None]
        x = u @ self.K[:2, :2].T + self.K[:2, 2]
        x[~(z > 0)] = np.nan
        return x

    def reprojection_errors(self) -> np.ndarray:
        """Pixel distance between each observation and its point's projection, shape ``(L,)``."""
        if len(self.obs_point) == 0:
            return np.zeros(0)
        proj = self.project(self.points[self.obs_point], self.obs_image)
        return np.linalg.norm(proj - self.obs_xy, axis=1)

    def per_image_reprojection_error(self) -> np.ndarray:
        """Mean reprojection error (px) of each image's observations, shape ``(n,)``; NaN if none."""
        return _mean_by(self.obs_image, self.reprojection_errors(), self.n_images)

    def per_point_reprojection_error(self) -> np.ndarray:
        """Mean reprojection error (px) of each point's observations, shape ``(m,)``; NaN if none."""
        return _mean_by(self.obs_point, self.reprojection_errors(), self.n_points)

    def scene_extent(self) -> float:
        """A robust size of the scene: the diagonal of the 2–98 % box of points and registered
        camera centres (a scalar, world units); 1.0 for an empty scene."""
        pts = self.points
        if len(pts) >= 10:
            lo, hi = np.percentile(pts, [2, 98], axis=0)
            pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
        allp = np.concatenate([pts, self.centers()[self.registered]], axis=0)
        if len(allp) < 2:
            return 1.0
        ext = float(np.linalg.norm(allp.max(axis=0) - allp.min(axis=0)))
        return ext if ext > 0 and np.isfinite(ext) else 1.0


def _mean_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Mean of ``values`` (L,) grouped by ``index`` (L,) into ``n`` bins; NaN for empty bins. (n,)"""
    total = np.bincount(index, weights=values, minlength=n)
    count = np.bincount(index, minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)
