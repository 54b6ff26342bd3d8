"""Synthetic scenes of the seed's experiments (Manning & Dyer 2003, §7.1).

A random internal calibration K (the §7.1 Matlab pseudocode, "wide" or "medium" lens), an object
made of two perpendicular squares with feature points spread uniformly over them, and cameras
with that same K placed at random so that every camera sees every point, with the object's
retinal "width" (the standard deviation of the projected points) at least ``object_width``
pixels in every view. Noise is "d pixels of uniform noise": each coordinate is displaced
independently by a uniform amount in [-d, +d] (§7.1, definition of the data-set term *noise*).

Camera convention: ``P_i = K [R_i | t_i]`` maps world points to pixels whose origin is the
centre of the top-left pixel; R_i maps world to camera coordinates, the camera looks along +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfmcal.errors import InvalidArgumentError
from sfmcal.linalg import homogeneous, normalize, rotation_about_axis

#: §7.1 pseudocode: ``lens_width_factor`` (0.2 for the "wide" lens, 0.6 for the "medium" lens).
LENS_WIDTH_FACTOR = {"wide": 0.2, "medium": 0.6}

# Relative motion between any two views must be "general" (Table 1 of the seed): we ask for a
# relative rotation of at least this many degrees and a baseline of at least this fraction of
# the object size, so that no pair is (close to) pure rotation or pure translation.
_MIN_PAIR_ROTATION_DEG = 5.0
_MIN_BASELINE = 0.1
# Largest turn (radians) of a camera about its centre to centre the object in the image.
_MAX_TURN = np.radians(10.0)


def _randpm(rng: np.random.Generator, size=None) -> np.ndarray:
    """The pseudocode's ``randpm()``: uniform in [-1, 1]."""
    return rng.uniform(-1.0, 1.0, size)


def random_K(
    rng: np.random.Generator, image_size: tuple[int, int] = (1000, 1000), lens: str = "wide"
) -> np.ndarray:
    """A random internal calibration matrix exactly as the §7.1 Matlab pseudocode makes it.

    rng: numpy Generator; image_size: (width, height) in pixels; lens: "wide" or "medium".
    Returns K (3, 3), upper triangular, K[2, 2] = 1. For a 1000x1000 image the focal length is
    about 200 px ("wide") or 600 px ("medium"), the skew within +-40 px and the principal point
    within +-15 % of the image middle.
    """
    if lens not in LENS_WIDTH_FACTOR:
        raise InvalidArgumentError(
            f"unknown lens {lens!r}: use one of {sorted(LENS_WIDTH_FACTOR)}"
        )
    w, h = float(image_size[0]), float(image_size[1])
    K = np.zeros((3, 3))
    K[0, 0] = 1.0 + _randpm(rng) * 0.2
    K[1, 1] = K[0, 0] + _randpm(rng) * 1.0 / 20.0  # pixel height similar to width
    factor = LENS_WIDTH_FACTOR[lens]
    K[0, 0] *= factor
    K[1, 1] *= factor
    K[0, 1] = _randpm(rng) * 1.0 / 25.0  # skew
    K[0, 2] = 0.5 + _randpm(rng) * 0.15  # principal point near the middle, +-15 %
    K[1, 2] = 0.5 + _randpm(rng) * 0.15
    K[2, 2] = 1.0
    return np.diag([w, h, 1.0]) @ K


def two_squares(rng: np.random.Generator, n_points: int) -> np.ndarray:
    """Points spread uniformly over two perpendicular unit squares sharing an edge (§7.1, Fig. 14).

    Square A lies in the plane z = 0, square B in the plane x = 0; they share the edge on the
    y axis. The cloud is shifted so that the centroid of the two squares is the origin.
    Returns points (n_points, 3).
    """
    u = rng.uniform(0.0, 1.0, (n_points, 2))
    on_a = rng.random(n_points) < 0.5
    pts = np.zeros((n_points, 3))
    pts[on_a, 0] = u[on_a, 0]
    pts[on_a, 1] = u[on_a, 1]
    pts[~on_a, 1] = u[~on_a, 0]
    pts[~on_a, 2] = u[~on_a, 1]
    return pts - np.array([0.25, 0.5, 0.25])  # centroid of the two squares


@dataclass
class SyntheticScene:
    """A random scene of §7.1 seen by n cameras with one K.

    K: (3, 3); R: (n, 3, 3) world-to-camera rotations; t: (n, 3); cameras: (n, 3, 4) with
    ``cameras[i] = K [R_i | t_i]``; points: (m, 3); tracks: (n, m, 2) noisy pixels;
    tracks_clean: (n, m, 2) exact projections; image_size: (width, height).
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    cameras: np.ndarray
    points: np.ndarray
    tracks: np.ndarray
    tracks_clean: np.ndarray
    image_size: tuple[int, int]

    @property
    def centers(self) -> np.ndarray:
        """Camera centres C_i = -R_i^T t_i, (n, 3)."""
        return -np.einsum("nji,nj->ni", self.R, self.t)


def _look_at(centers: np.ndarray, targets: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """World-to-camera rotations (B, 3, 3) whose +z axis points from centers to targets (B, 3),
    rolled by ``roll`` (B,) radians about that axis."""
    z = normalize(targets - centers)
    helper = np.where(np.abs(z[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x = normalize(np.cross(helper, z))
    y = np.cross(z, x)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    return np.stack([c * x - s * y, s * x + c * y, z], axis=1)  # rows: camera axes in world


def _retinal_width(pix: np.ndarray) -> np.ndarray:
    """§7.1 object "width": std of the projected points (RMS distance to their centroid).

    pix: (..., m, 2) -> (...)
    """
    d = pix - pix.mean(axis=-2, keepdims=True)
    return np.sqrt(np.mean(np.sum(d**2, axis=-1), axis=-1))


def _project(K, R, C, points):
    """Pixels (B, m, 2) and depths (B, m) of points (m, 3) in cameras K [R | -R C]."""
    cam = R @ (points.T[None] - C[:, :, None])  # (B, 3, m)
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = cam[:, :2] / depth[:, None]
    pix = np.einsum("ij,bjm->bmi", K[:2, :2], xy) + K[:2, 2]
    return pix, depth


def _candidate_cameras(rng, K, points, image_size, object_width, noise, n_cand, probe=None):
    """n_cand random cameras looking at the object; returns R, t, C, pixels, valid mask.

    probe: (k, 3) points used to choose distance and heading (default: all points); the
    final checks always use every point.
    """
    probe = points if probe is None else probe
    w, h = image_size
    direction = normalize(rng.normal(size=(n_cand, 3)))
    target = rng.normal(scale=0.05, size=(n_cand, 3))  # look near the object's centre
    roll = rng.uniform(-np.pi, np.pi, n_cand)
    goal = object_width * rng.uniform(1.02, 1.25, n_cand)
    R = _look_at(-direction, np.zeros_like(direction), roll)  # the axis is +direction
    # The camera sits at target - d * direction; the depth of p_j is d + (p_j - target).direction,
    # so every point is in front (with a margin) for d above d_lo. The retinal width falls
    # monotonically with d there: bisect log d for width = goal.
    rel = np.einsum("bj,mj->bm", direction, probe) - np.sum(direction * target, axis=1)[:, None]
    d_lo = np.maximum(-rel.min(axis=1), 0.0) / 0.95 + 1e-3
    lo, hi = np.log(d_lo), np.log(np.full(n_cand, 1e3))
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        pix, _ = _project(K, R, target - np.exp(mid)[:, None] * direction, probe)
        too_wide = _retinal_width(pix) > goal
        lo = np.where(too_wide, mid, lo)
        hi = np.where(too_wide, hi, mid)
    dist = np.exp(hi)
    C = target - dist[:, None] * direction
    # Turn each camera about its centre so that the middle of the object's bounding box falls
    # on the middle of the image (a wide lens sees the near parts of the object much larger).
    pix, _ = _project(K, R, C, probe)
    box_mid = 0.5 * (pix.min(axis=1) + pix.max(axis=1))
    Kinv = np.linalg.inv(K)
    ray_from = normalize(homogeneous(box_mid) @ Kinv.T)
    ray_to = normalize(np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0]) @ Kinv.T)
    axis = np.cross(ray_from, ray_to)
    angle = np.minimum(np.arcsin(np.clip(np.linalg.norm(axis, axis=1), 0.0, 1.0)), _MAX_TURN)
    R = rotation_about_axis(axis, angle) @ R
    t = -np.einsum("bij,bj->bi", R, C)
    pix, depth = _project(K, R, C, points)
    margin = noise + 1.0
    inside = (
        (pix[..., 0] >= margin)
        & (pix[..., 0] <= w - 1 - margin)
        & (pix[..., 1] >= margin)
        & (pix[..., 1] <= h - 1 - margin)
    )
    # In front with some depth margin, so that no point is nearly on the principal plane.
    valid = np.all(depth > 0.05 * dist[:, None], axis=1) & np.all(inside, axis=1)
    valid &= _retinal_width(np.where(np.isfinite(pix), pix, 0.0)) >= object_width
    return R, t, C, pix, valid


def _in_general_motion(R_b: np.ndarray, C_b: np.ndarray, Rs: list, Cs: list) -> bool:
    """Whether a camera (R_b (3, 3), centre C_b (3,)) is in general motion with every camera
    placed so far (relative rotation >= _MIN_PAIR_ROTATION_DEG, baseline >= _MIN_BASELINE)."""
    for Ra, Ca in zip(Rs, Cs):
        cos_angle = (np.trace(R_b @ Ra.T) - 1.0) / 2.0
        angle = np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0)))
        if angle < _MIN_PAIR_ROTATION_DEG or np.linalg.norm(C_b - Ca) < _MIN_BASELINE:
            return False
    return True


def _place_cameras(rng: np.random.Generator, K: np.ndarray, n_views: int, n_points: int, image_size,
                   object_width: float, noise: float) -> tuple[np.ndarray, list, list]:
    """One attempt at a §7.1 scene: the object (:func:`two_squares`) and up to 10 batches of
    candidate cameras (:func:`_candidate_cameras`), kept in order when valid and in general
    motion with those kept before. returns points (m, 3) and the lists of R (3, 3) and t (3,)
    kept (fewer than n_views when the attempt failed)."""
    points = two_squares(rng, n_points)
    probe = points[:200]  # distance and heading from a subsample; all points checked
    Rs, ts, Cs = [], [], []
    for _batch in range(10):
        R, t, C, _, valid = _candidate_cameras(
            rng, K, points, image_size, object_width, noise, max(32, 4 * n_views), probe
        )
        for b in np.flatnonzero(valid):
            if _in_general_motion(R[b], C[b], Rs, Cs):
                Rs.append(R[b])
                ts.append(t[b])
                Cs.append(C[b])
                if len(Rs) == n_views:
                    return points, Rs, ts
    return points, Rs, ts


def random_scene(
    rng: np.random.Generator,
    n_views: int,
    lens: str = "wide",
    object_width: float = 170.0,
    noise: float = 0.0,
    image_size: tuple[int, int] = (1000, 1000),
    n_points: int = 100,
    K: np.ndarray | None = None,
) -> SyntheticScene:
    """A random §7.1 scene: two perpendicular squares seen by ``n_views`` cameras with one K.

    rng: numpy Generator; n_views >= 1; lens: "wide" | "medium" (ignored when K is given);
    object_width: minimum retinal width in px (std of the projected points, §7.1) in every view;
    noise: d of "d pixels of uniform noise" (each coordinate + U[-d, d]); image_size: (w, h);
    n_points: m; K: optional (3, 3) to use instead of :func:`random_K`.

    Every point is in front of every camera and inside every image (clean projections at least
    ``noise + 1`` px from the border); camera directions, roll and distance are random; every
    pair of views is in general motion (relative rotation >= 5 deg, baseline >= 0.1 of the
    object size). Candidates are drawn in batches and rejected until the constraints hold.
    Returns a :class:`SyntheticScene` with tracks (n_views, n_points, 2).
    """
    if n_views < 1 or n_points < 1:
        raise InvalidArgumentError("random_scene needs n_views >= 1 and n_points >= 1")
    if K is None:
        K = random_K(rng, image_size, lens)
    K = np.asarray(K, dtype=float)
    for _attempt in range(10):
        points, Rs, ts = _place_cameras(rng, K, n_views, n_points, image_size, object_width, noise)
        if len(Rs) == n_views:
            break
    else:
        raise InvalidArgumentError(
            f"could not place {n_views} cameras with object width >= {object_width} px in a "
            f"{image_size[0]}x{image_size[1]} image: lower object_width or use another lens",
        )
    R = np.array(Rs)
    t = np.array(ts)
    cameras = K @ np.concatenate([R, t[:, :, None]], axis=2)
    Xh = np.concatenate([points, np.ones((n_points, 1))], axis=1)
    proj = np.einsum("nij,mj->nmi", cameras, Xh)
    clean = proj[..., :2] / proj[..., 2:3]
    tracks = clean + rng.uniform(-noise, noise, clean.shape) if noise > 0 else clean.copy()
    return SyntheticScene(
        K=K,
        R=R,
        t=t,
        cameras=cameras,
        points=points,
        tracks=tracks,
        tracks_clean=clean,
        image_size=(int(image_size[0]), int(image_size[1])),
    )


def turntable_scene(
    rng: np.random.Generator,
    n_views: int,
    K: np.ndarray,
    noise: float = 0.0,
    image_size: tuple[int, int] = (640, 480),
    n_points: int = 300,
    elevation_deg: float = 25.0,
    arc_deg: float = 300.0,
) -> SyntheticScene:
    """A turntable sequence: ``n_views`` cameras with one K on a horizontal circle around the world
    y axis (the turntable's), all at one height looking at the object at the origin, spread over
    ``arc_deg`` degrees of azimuth — like Middlebury's templeRing. Every pair rotates about the
    same axis: a critical motion (Sturm 1997; the seed's §6.1) for the full K.

    K: (3, 3); noise: d of "d pixels of uniform noise"; image_size: (w, h); n_points: m random
    points in a unit cube at the origin; elevation_deg: how far the cameras look down on it.
    The distance is chosen so the object fills about half the image. Returns a
    :class:`SyntheticScene` (all points in front of every camera and inside every image).
    """
    if n_views < 3 or n_points < 8:
        raise InvalidArgumentError("turntable_scene needs n_views >= 3 and n_points >= 8")
    K = np.asarray(K, dtype=float)
    w, h = image_size
    points = rng.uniform(-0.5, 0.5, (n_points, 3))
    dist = 1.8 * K[0, 0] / min(w, h)  # the unit cube spans ~ half the shorter side
    az = np.radians(np.linspace(0.0, arc_deg, n_views, endpoint=False) + rng.uniform(-3, 3, n_views))
    el = np.radians(elevation_deg)
    C = dist * np.stack([np.cos(el) * np.sin(az), np.full(n_views, np.sin(el)), np.cos(el) * np.cos(az)], 1)
    # look at the origin with the camera's x axis horizontal (no roll about the optical axis)
    z = -normalize(C)
    x = normalize(np.cross([0.0, -1.0, 0.0], z))
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    t = -np.einsum("nij,nj->ni", R, C)
    cameras = K @ np.concatenate([R, t[:, :, None]], axis=2)
    Xh = np.concatenate([points, np.ones((n_points, 1))], axis=1)
    proj = np.einsum("nij,mj->nmi", cameras, Xh)
    if not np.all(proj[..., 2] > 0):
        raise InvalidArgumentError("turntable_scene: a point is behind a camera")
    clean = proj[..., :2] / proj[..., 2:3]
    if not (np.all(clean > noise + 1) and np.all(clean[..., 0] < w - 2 - noise) and np.all(clean[..., 1] < h - 2 - noise)):
        raise InvalidArgumentError("turntable_scene: the object leaves the image; use a longer focal length")
    tracks = clean + rng.uniform(-noise, noise, clean.shape) if noise > 0 else clean.copy()
    return SyntheticScene(K=K, R=R, t=t, cameras=cameras, points=points, tracks=tracks, tracks_clean=clean,
                          image_size=(int(w), int(h)))
