"""Camera pairs of each motion class of Table 1 (seed §6.1), for tests and the threshold study.

``camera_pair(rng, motion_class, K)`` draws two metric views ``K [R_a | t_a]``, ``K [R_b | t_b]``
looking at a cloud of points in front of both, related by a motion of the requested class:

* "no motion": identical views;                 "pure translation": theta = 0, gamma != 0;
* "unifocal": rotation about the optical centre; "turntable": gamma = 0, axis off the centre;
* "transfocal": axis through the centre, gamma != 0;  "general": everything non-zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfmcal.linalg import normalize, rotation_about_axis


@dataclass(frozen=True)
class CameraPair:
    """K (3,3); R_a, R_b (3,3) world-to-camera; t_a, t_b (3,); points (n,3) seen by both."""

    K: np.ndarray
    R_a: np.ndarray
    t_a: np.ndarray
    R_b: np.ndarray
    t_b: np.ndarray
    points: np.ndarray

    @property
    def cameras(self) -> tuple[np.ndarray, np.ndarray]:
        """The two 3x4 camera matrices."""
        return self.K @ np.c_[self.R_a, self.t_a], self.K @ np.c_[self.R_b, self.t_b]

    def project(self, noise: float = 0.0, rng: np.random.Generator | None = None):
        """Pixel projections (n,2), (n,2), with uniform noise in [-noise, noise] per coordinate."""
        out = []
        for P in self.cameras:
            x = np.c_[self.points, np.ones(len(self.points))] @ P.T
            x = x[:, :2] / x[:, 2:]
            if noise > 0:
                x = x + rng.uniform(-noise, noise, size=x.shape)
            out.append(x)
        return out[0], out[1]


def _look_at(center, target, rng):
    z = normalize(target - center)
    up = normalize(rng.normal(size=3))
    x = normalize(np.cross(up, z))
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes in world coordinates (world-to-camera)


def camera_pair(rng: np.random.Generator, motion_class: str, K: np.ndarray, n_points: int = 200,
                angle_range=(0.15, 0.6)) -> CameraPair:
    """A pair of views of the class (see module docstring); points spread in a 2-unit box at the
    origin, camera A about 5 units away; rotation angles drawn from ``angle_range`` (radians)."""
    pts = rng.uniform(-1.0, 1.0, size=(n_points, 3))
    C_a = normalize(rng.normal(size=3)) * 5.0
    R_a = _look_at(C_a, np.zeros(3), rng)
    t_a = -R_a @ C_a
    ang = rng.uniform(*angle_range)
    side = normalize(np.cross(C_a, rng.normal(size=3)))
    if motion_class == "no motion":
        R_d, C_b = np.eye(3), C_a
    elif motion_class == "pure translation":
        R_d, C_b = np.eye(3), C_a + side * rng.uniform(0.5, 1.5)
    elif motion_class == "unifocal":
        R_d, C_b = rotation_about_axis(rng.normal(size=3), ang), C_a
    elif motion_class == "turntable":
        # rotate the camera about an axis through the scene centre, perpendicular-ish to the view
        axis = normalize(np.cross(C_a, rng.normal(size=3)))
        R_w = rotation_about_axis(axis, ang)  # world motion of the camera centre about the origin
        C_b = R_w @ C_a
        R_d = R_w
    elif motion_class == "transfocal":
        # slide along the axis and spin about it: the axis through C_a, pointing roughly at the scene
        axis = normalize(-C_a + 0.8 * rng.normal(size=3))
        R_d = rotation_about_axis(axis, ang)
        C_b = C_a + axis * rng.uniform(0.5, 1.5)
    elif motion_class == "general":
        axis = normalize(np.cross(C_a, rng.normal(size=3)) + 0.5 * normalize(rng.normal(size=3)))
        R_w = rotation_about_axis(axis, ang)
        C_b = R_w @ C_a + axis * rng.uniform(0.5, 1.5) * np.sign(rng.uniform(-1, 1))
        R_d = R_w
    else:
        raise ValueError(f"unknown motion class {motion_class!r}")
    # camera B's orientation: the world rotation R_d applied to camera A's axes
    R_b = R_a @ R_d.T
    t_b = -R_b @ C_b
    return CameraPair(np.asarray(K, float), R_a, t_a, R_b, t_b, pts)
