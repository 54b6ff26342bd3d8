"""A small rendered scene with exact ground truth: the project's own sample images.

The scene is the seed's calibration box of §7.6.1 (three walls meeting at one vertex, their
inside faces seen: two upright walls and the box's bottom) standing on a floor, with a small
cube, a leaning plank and a triangular prism, so the scene is far from planar. Every face is a
planar convex polygon carrying its own procedural texture (multi-scale noise, coloured blobs,
random polygons, glyphs, strokes; a different palette per face, nothing periodic) so that SIFT
finds thousands of distinctive features.

The renderer is a ray caster in numpy: one ray per sub-sample (``supersample``² per pixel,
averaged), a depth test over all faces, per-face trilinear mip-mapped texture lookups (bilinear
within a level, OpenCV ``remap``) and Lambertian shading with a directional light plus ambient.
No GPU, no external assets, no downloads; the same seed gives the same bytes.

Conventions (the project's, see DESIGN.md): pixel coordinates with the origin at the centre of
the top-left pixel; a world point X projects to ``x ~ K [R | t] X``; ``R`` is world-to-camera,
camera centre ``C = -R^T t``; the camera looks along its +z axis, x right, y down. World frame:
the box vertex at the origin, z up, the floor at z = 0, metres.

Regenerate the committed set::

    python -m pipeline.sample_scene -o sample_images --seed 6 --views 10 --size 1024x768
"""

from __future__ import annotations

import argparse
import json
import os
import string
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sfmcal.errors import SfmcalError
from pipeline.errors import OutputError, UsageError, exit_code, user_message
from sfmcal.linalg import normalize

DEFAULT_SEED = 6
DEFAULT_VIEWS = 10
DEFAULT_SIZE = (1024, 768)

#: The sample camera at 1024x768: fx != fy, zero skew, principal point off-centre
#: (the image centre is (511.5, 383.5) in the pixel-centre convention).
K_1024x768 = np.array([[900.0, 0.0, 530.5], [0.0, 880.0, 371.25], [0.0, 0.0, 1.0]])

#: Directional light (unit vector towards the light), ambient and diffuse weights.
#: Texture recipe: noise octaves (texels) and one shape per this many texels of face area.
#: Chosen by measurement: ~4000 SIFT features per 1024x768 view at ~0.75 MB of PNG each
#: (finer octaves and denser shapes give more features but PNGs over 1 MB).
NOISE_SCALES = [256, 96]
TEXELS_PER_SHAPE = 800
LIGHT_DIRECTION = normalize(np.array([0.55, 0.35, 0.80]))
AMBIENT = 0.38
DIFFUSE = 0.62
#: Colour of rays that hit nothing (flat: no features there). RGB in [0, 1].
BACKGROUND_RGB = np.array([0.80, 0.84, 0.88])
#: The point the cameras look at (jittered per view), near the box vertex, metres.
TARGET = np.array([0.42, 0.42, 0.28])


# --------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------


@dataclass
class Face:
    """A planar convex polygon with a texture.

    ``X = origin + p * e1 + q * e2`` for local coordinates ``(p, q)`` (metres); ``polygon``
    (M, 2) holds the vertices in local coordinates; the texture covers the polygon's bounding box
    ``[p0, p1] x [q0, q1]`` at ``density`` texels per metre, texel (row i, column j) centred at
    ``(p0 + (j + 0.5) / density, q1 - (i + 0.5) / density)`` (see :meth:`texel`). ``pyramid`` is the mip-map
    (level 0 first), each (H_l, W_l, 3) float32 RGB in [0, 1].
    """

    name: str
    origin: np.ndarray  # (3,)
    e1: np.ndarray  # (3,)
    e2: np.ndarray  # (3,)
    polygon: np.ndarray  # (M, 2)
    density: float
    pyramid: list = field(default_factory=list)

    @property
    def normal(self) -> np.ndarray:
        """Unit normal e1 x e2, (3,)."""
        return np.cross(self.e1, self.e2)

    @property
    def lo(self) -> np.ndarray:
        """(2,) lower corner (p0, q0) of the texture rectangle."""
        return self.polygon.min(axis=0)

    @property
    def hi(self) -> np.ndarray:
        """(2,) upper corner (p1, q1) of the texture rectangle."""
        return self.polygon.max(axis=0)

    def texel(self, p: np.ndarray, q: np.ndarray):
        """Local coordinates (N,), (N,) -> texel coordinates (column x, row y), each (N,).

        Column 0 is at p0, row 0 at q1 (rows run towards -q), so a texture reads upright and
        unmirrored seen from the side the normal points to, with e1 to the right.
        """
        return (p - self.lo[0]) * self.density - 0.5, (self.hi[1] - q) * self.density - 0.5

    def vertices(self) -> np.ndarray:
        """World coordinates of the polygon's vertices, (M, 3)."""
        return self.origin + self.polygon[:, :1] * self.e1 + self.polygon[:, 1:] * self.e2

    def to_world(self, pq: np.ndarray) -> np.ndarray:
        """Local (N, 2) -> world (N, 3)."""
        pq = np.asarray(pq, dtype=float)
        return self.origin + pq[..., :1] * self.e1 + pq[..., 1:] * self.e2

    def half_planes(self) -> np.ndarray:
        """(M, 3) rows (a, b, c): the polygon is ``a p + b q <= c`` for every row."""
        P = self.polygon
        Q = np.roll(P, -1, axis=0)
        edge = Q - P
        nrm = np.stack([edge[:, 1], -edge[:, 0]], axis=1)  # outward for counter-clockwise
        c = np.einsum("ij,ij->i", nrm, P)
        centroid = P.mean(axis=0)
        flip = nrm @ centroid > c  # clockwise polygon: flip the inequalities
        nrm[flip] *= -1
        c[flip] *= -1
        return np.concatenate([nrm, c[:, None]], axis=1)


@dataclass
class Scene:
    """Faces in a fixed order (``face_id`` indexes this list) and the seed they were made with."""

    faces: list
    seed: int


def face_from_points(name: str, points: np.ndarray, density: float, outward_from=None) -> Face:
    """A Face through the coplanar convex polygon ``points`` (M, 3), in order.

    The normal is right-handed in the given order, or, with ``outward_from`` (3,), points away
    from that point (the order is reversed if needed).
    """
    P = np.asarray(points, dtype=float)
    if outward_from is not None:
        n = np.cross(P[1] - P[0], P[2] - P[0])
        if n @ (P.mean(axis=0) - np.asarray(outward_from, float)) < 0:
            P = P[::-1]
    o = P[0]
    e1 = normalize(P[1] - P[0])
    n = normalize(np.cross(P[1] - P[0], P[2] - P[0]))
    e2 = np.cross(n, e1)
    local = np.stack([(P - o) @ e1, (P - o) @ e2], axis=1)
    off = np.abs((P - o) @ n).max()
    if off > 1e-9:
        raise ValueError(f"face {name}: points are not coplanar ({off:.2e})")
    return Face(name, o, e1, e2, local, density)


def _box_faces(prefix: str, center_xy, half: float, height: float, z0: float, yaw: float, density: float):
    """The five visible faces (4 sides + top) of an upright square box, yawed about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    ux, uy = np.array([c, s, 0.0]) * half, np.array([-s, c, 0.0]) * half
    base = np.array([center_xy[0], center_xy[1], z0])
    up = np.array([0.0, 0.0, height])
    b = [base - ux - uy, base + ux - uy, base + ux + uy, base - ux + uy]
    faces = [face_from_points(f"{prefix}_top", [p + up for p in b], density)]
    for k in range(4):
        p, q = b[k], b[(k + 1) % 4]
        faces.append(face_from_points(f"{prefix}_side{k}", [p, q, q + up, p + up], density))
    return faces


def _prism_faces(prefix: str, center_xy, length: float, width: float, height: float, yaw: float, density: float):
    """A triangular prism (a ridge) lying on the floor: two triangles and two sloped sides."""
    c, s = np.cos(yaw), np.sin(yaw)
    ax = np.array([c, s, 0.0]) * (length / 2)  # ridge direction
    ac = np.array([-s, c, 0.0]) * (width / 2)  # across
    base = np.array([center_xy[0], center_xy[1], 0.0])
    up = np.array([0.0, 0.0, height])
    a0, a1 = base - ax, base + ax
    tri0 = [a0 - ac, a0 + ac, a0 + up * 1.0 + ac * 0.3]  # ridge off-centre: asymmetric
    tri1 = [a1 - ac, a1 + ac, a1 + up * 1.0 + ac * 0.3]
    inside = base + up * 0.3
    return [
        face_from_points(f"{prefix}_end0", tri0, density, inside),
        face_from_points(f"{prefix}_end1", tri1, density, inside),
        face_from_points(f"{prefix}_slope0", [tri0[0], tri1[0], tri1[2], tri0[2]], density, inside),
        face_from_points(f"{prefix}_slope1", [tri0[1], tri1[1], tri1[2], tri0[2]], density, inside),
    ]


def scene_geometry() -> list:
    """The faces of the sample scene without textures (list of Face), in face-id order.

    0 wall_x (plane x = 0, x, y in [0, 1] m), 1 wall_y (plane y = 0), 2 box_bottom (z = 0.01),
    3 floor (z = 0, x, y in [-2.5, 4.5]), then the cube (5 faces), the plank and the prism
    (4 faces). The normals of the box's faces point inside the box.
    """
    wall_d, obj_d, floor_d = 560.0, 560.0, 280.0
    faces = [
        face_from_points("wall_x", [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]], wall_d),
        face_from_points("wall_y", [[1, 0, 0], [0, 0, 0], [0, 0, 1], [1, 0, 1]], wall_d),
        face_from_points("box_bottom", [[0, 0, 0.01], [1, 0, 0.01], [1, 1, 0.01], [0, 1, 0.01]], wall_d),
        face_from_points("floor", [[-2.5, -2.5, 0], [4.5, -2.5, 0], [4.5, 4.5, 0], [-2.5, 4.5, 0]], floor_d),
    ]
    faces += _box_faces("cube", (0.64, 0.56), 0.15, 0.30, 0.01, np.deg2rad(27.0), obj_d)
    # A plank leaning on wall_x: foot on the box bottom at x = 0.38, top on the wall at z = 0.62.
    faces.append(
        face_from_points(
            "plank", [[0.38, 0.10, 0.01], [0.38, 0.34, 0.01], [0.0, 0.34, 0.62], [0.0, 0.10, 0.62]], obj_d
        )
    )
    faces += _prism_faces("prism", (1.55, 0.45), 0.75, 0.42, 0.34, np.deg2rad(62.0), obj_d)
    return faces


# --------------------------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------------------------

_GLYPHS = string.ascii_letters + string.digits + "#%&@?"
_FONTS = [
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
    cv2.FONT_HERSHEY_PLAIN,
]


def _noise(rng: np.random.Generator, h: int, w: int, channels: int, scales, slope: float) -> np.ndarray:
    """Multi-scale value noise (h, w, channels) float32, roughly zero-mean, unit-ish std."""
    out = np.zeros((h, w, channels), np.float32)
    for sc in scales:
        gh, gw = int(np.ceil(h / sc)) + 3, int(np.ceil(w / sc)) + 3
        g = rng.standard_normal((gh, gw, channels)).astype(np.float32)
        up = cv2.resize(g, (gw * sc, gh * sc), interpolation=cv2.INTER_CUBIC)
        oy, ox = rng.integers(0, sc, size=2)
        up = up[oy + sc : oy + sc + h, ox + sc : ox + sc + w]
        out += up.reshape(h, w, channels) * (sc / scales[0]) ** slope
    return out / (np.std(out) + 1e-6)


def _palette_colour(rng: np.random.Generator, hue: float, n: int) -> np.ndarray:
    """n random RGB uint8 colours (n, 3) around ``hue`` (degrees) with wide value spread."""
    h = (hue + rng.choice([0.0, 0.0, 35.0, -35.0, 180.0], size=n) + rng.normal(0, 12, n)) % 360
    s = rng.uniform(0.25, 1.0, n)
    v = rng.choice([0.12, 0.35, 0.6, 0.92], size=n) + rng.uniform(-0.1, 0.08, n)
    hsv = np.stack([h, s, np.clip(v, 0, 1)], axis=1).astype(np.float32)[None]
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]
    return np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)


def make_texture(rng: np.random.Generator, h: int, w: int, hue: float) -> np.ndarray:
    """A rich, non-periodic texture (h, w, 3) float32 RGB in [0, 1], palette around ``hue``.

    Layers: a multi-scale noise background (hue, saturation and value vary), then, in random
    order, filled ellipses, random polygons, glyph strings and strokes with sizes spread
    log-uniformly from a few texels to a tenth of the face, all coloured from the face's palette.
    """
    n = _noise(rng, h, w, 3, NOISE_SCALES, 0.6)
    hsv = np.empty((h, w, 3), np.float32)
    hsv[..., 0] = (hue + 25.0 * n[..., 0]) % 360
    hsv[..., 1] = np.clip(0.45 + 0.15 * n[..., 1], 0.05, 1)
    hsv[..., 2] = np.clip(0.55 + 0.16 * n[..., 2], 0.05, 1)
    img = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255 + 0.5, 0, 255).astype(np.uint8)

    n_shapes = int(h * w / TEXELS_PER_SHAPE)
    kinds = rng.choice(4, size=n_shapes, p=[0.36, 0.24, 0.28, 0.12])
    colours = _palette_colour(rng, hue, n_shapes)
    sizes = np.exp(rng.uniform(np.log(3.0), np.log(max(6.0, min(h, w, 1200) / 10)), n_shapes))
    # 90 % of the shapes at most 22 texels across (fine detail: SIFT's features), the rest up to
    # a tenth of the face (large-scale structure that keeps the texture non-uniform)
    sizes = np.where(rng.random(n_shapes) < 0.9, np.minimum(sizes, 22.0), sizes)
    cx = rng.uniform(-10, w + 10, n_shapes)
    cy = rng.uniform(-10, h + 10, n_shapes)
    for k in range(n_shapes):
        col = tuple(int(c) for c in colours[k])
        r = float(sizes[k])
        centre = (int(cx[k]), int(cy[k]))
        if kinds[k] == 0:  # ellipse
            axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.35, 1.0))))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        elif kinds[k] == 1:  # random polygon (star-shaped, possibly concave)
            m = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, m))
            rad = r * rng.uniform(0.4, 1.2, m)
            pts = np.stack([cx[k] + rad * np.cos(ang), cy[k] + rad * np.sin(ang)], 1)
            cv2.fillPoly(img, [np.round(pts).astype(np.int32)], col, cv2.LINE_AA)
        elif kinds[k] == 2:  # glyph string
            text = "".join(rng.choice(list(_GLYPHS), size=int(rng.integers(1, 5))))
            font = _FONTS[int(rng.integers(len(_FONTS)))]
            scale = max(0.3, r / 14.0)
            thick = max(1, int(round(scale * rng.uniform(1.0, 2.5))))
            cv2.putText(img, text, centre, font, scale, col, thick, cv2.LINE_AA)
        else:  # stroke
            ang = rng.uniform(0, np.pi)
            ln = r * rng.uniform(1.5, 4.0)
            p2 = (int(cx[k] + ln * np.cos(ang)), int(cy[k] + ln * np.sin(ang)))
            cv2.line(img, centre, p2, col, max(1, int(r / 6)), cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


def build_pyramid(tex: np.ndarray) -> list:
    """Mip-map levels of a (H, W, 3) float32 texture, level 0 first, down to ~8 texels."""
    levels = [np.ascontiguousarray(tex, dtype=np.float32)]
    while min(levels[-1].shape[:2]) > 8 and len(levels) < 12:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def textured_scene(faces: list, seed: int, min_texels: int = 0) -> Scene:
    """A Scene of ``faces`` (list of Face, textured in place): each face its own texture
    (:func:`make_texture`, a hue per face, every draw from ``default_rng(seed)``) of its extent
    at its density, at least ``min_texels`` on a side (so a narrow face still gets shapes)."""
    rng = np.random.default_rng(seed)
    hues = rng.permutation(np.linspace(0.0, 360.0, len(faces), endpoint=False))
    for face, hue in zip(faces, hues):
        ext = face.polygon.max(axis=0) - face.lo
        w, h = (max(min_texels, int(np.ceil(e * face.density))) for e in ext)
        face.pyramid = build_pyramid(make_texture(rng, h, w, float(hue)))
    return Scene(faces, seed)


def build_scene(seed: int = DEFAULT_SEED) -> Scene:
    """The textured sample scene; the textures are a function of ``seed`` only."""
    return textured_scene(scene_geometry(), seed)


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


def scaled_K(size=DEFAULT_SIZE) -> np.ndarray:
    """The sample camera's K for an image of ``size`` (w, h): K_1024x768 rescaled, (3, 3).

    Scaling keeps the pixel-centre convention: ``c' = (c + 0.5) * s - 0.5``.
    """
    w, h = size
    sx, sy = w / DEFAULT_SIZE[0], h / DEFAULT_SIZE[1]
    K = K_1024x768.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def look_at(center: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera R (3, 3) of a camera at ``center`` looking at ``target``, world z up,
    then rolled by ``roll`` radians about its optical axis."""
    z = normalize(target - center)
    x = normalize(np.cross(z, [0.0, 0.0, 1.0]))
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R


def rotation_angle(R: np.ndarray) -> float:
    """Angle (radians) of a rotation matrix (3, 3)."""
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def camera_poses(rng: np.random.Generator, n_views: int, distance=(2.2, 3.4), min_baseline: float = 0.3) -> list:
    """``n_views`` poses [(R (3, 3), t (3,))] around the box vertex, from general motions.

    Centres lie in the open octant (azimuth 12-78°, elevation 18-58°, ``distance`` = 2.2-3.4 m
    by default from a target near the vertex, jittered), roll within ±22°; each view is 10-35°
    of rotation from the previous one and ≥ ``min_baseline`` (0.3 m) away, so the motion is
    neither pure rotation nor on one circle. The defaults give the committed sample set's poses.
    """
    poses: list = []
    for _ in range(200000):
        if len(poses) == n_views:
            break
        az = np.deg2rad(rng.uniform(12, 78))
        el = np.deg2rad(rng.uniform(18, 58))
        dist = rng.uniform(distance[0], distance[1])
        target = TARGET + rng.uniform(-0.12, 0.12, 3)
        C = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        R = look_at(C, target, np.deg2rad(rng.uniform(-22, 22)))
        if poses:
            Rp, tp = poses[-1]
            ang = np.rad2deg(rotation_angle(R @ Rp.T))
            if not 10.0 <= ang <= 35.0 or np.linalg.norm(C + Rp.T @ tp) < min_baseline:
                continue
        poses.append((R, -R @ C))
    if len(poses) < n_views:  # pragma: no cover - the sampler accepts easily
        raise RuntimeError("could not sample camera poses")
    return poses


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


def _projected_bbox(face: Face, K, R, t, w_s: int, h_s: int, s: int):
    """Sub-sample index box (r0, r1, c0, c1) that contains the face's image, or the whole grid."""
    Xc = face.vertices() @ R.T + t
    if np.any(Xc[:, 2] <= 1e-6):
        return 0, h_s, 0, w_s
    x = Xc @ K.T
    uv = x[:, :2] / x[:, 2:]
    # sub-sample index J has u = (J + 0.5) / s - 0.5  =>  J = (u + 0.5) * s - 0.5
    J = (uv + 0.5) * s - 0.5
    c0, r0 = np.floor(J.min(axis=0)).astype(int) - 2
    c1, r1 = np.ceil(J.max(axis=0)).astype(int) + 3
    return max(0, r0), min(h_s, r1), max(0, c0), min(w_s, c1)


def cast(scene: Scene, K, R, t, size, supersample: int = 1, offset: float | None = None):
    """Nearest face along every sub-sample ray.

    Sub-sample (row I, column J) of an image ``size`` = (w, h) has pixel coordinates
    ``u = (J + 0.5) / s - 0.5``, ``v = (I + 0.5) / s - 0.5`` (s = supersample), so s = 1 gives
    the pixel centres. Returns depth (h*s, w*s) float64 — the camera-frame z of the hit point,
    inf where nothing is hit — and face_id (h*s, w*s) int32 (-1 for nothing). The hit point is
    ``X = C + depth * R^T K^-1 (u, v, 1)``.
    """
    w, h = size
    s = int(supersample)
    w_s, h_s = w * s, h * s
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    C = -R.T @ t
    M = R.T @ np.linalg.inv(K)  # world ray direction = M @ (u, v, 1); its camera z is 1
    us = (np.arange(w_s) + 0.5) / s - 0.5
    vs = (np.arange(h_s) + 0.5) / s - 0.5
    depth = np.full((h_s, w_s), np.inf)
    fid = np.full((h_s, w_s), -1, np.int32)
    for k, face in enumerate(scene.faces):
        r0, r1, c0, c1 = _projected_bbox(face, K, R, t, w_s, h_s, s)
        if r1 <= r0 or c1 <= c0:
            continue
        u = us[None, c0:c1]
        v = vs[r0:r1, None]
        n = face.normal
        nM = n @ M
        denom = nM[0] * u + nM[1] * v + nM[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (n @ (face.origin - C)) / denom
        rel = C - face.origin
        e1M, e2M = face.e1 @ M, face.e2 @ M
        p = face.e1 @ rel + z * (e1M[0] * u + e1M[1] * v + e1M[2])
        q = face.e2 @ rel + z * (e2M[0] * u + e2M[1] * v + e2M[2])
        ok = (z > 1e-6) & (z < depth[r0:r1, c0:c1])
        for a, b, c in face.half_planes():
            ok &= a * p + b * q <= c + 1e-12
        depth[r0:r1, c0:c1][ok] = z[ok]
        fid[r0:r1, c0:c1][ok] = k
    return depth, fid


def _sample_level(level: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (N,) texel coordinates in one mip level -> (N, 3)."""
    n = x.size
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.concatenate([x, np.zeros(pad)]).astype(np.float32).reshape(rows, cols)
    my = np.concatenate([y, np.zeros(pad)]).astype(np.float32).reshape(rows, cols)
    out = cv2.remap(level, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    return out.reshape(-1, 3)[:n]


def _shade_face(face: Face, C, M, K, u, v, z, s: int) -> np.ndarray:
    """Shaded RGB (N, 3) of hits on one face at sub-samples (u, v) (N,) with depth z (N,)."""
    d = (M @ np.stack([u, v, np.ones_like(u)])).T  # (N, 3) world directions, camera z = 1
    X = C + z[:, None] * d
    rel = X - face.origin
    p = rel @ face.e1
    q = rel @ face.e2
    tx, ty = face.texel(p, q)
    # Mip level from the footprint of one sub-sample on the face (isotropic compromise).
    n = face.normal
    cos_inc = np.abs(d @ n) / np.linalg.norm(d, axis=1)
    f = np.sqrt(K[0, 0] * K[1, 1])
    foot = z * np.linalg.norm(d, axis=1) / (f * s) / np.sqrt(np.maximum(cos_inc, 1e-3))
    lod = np.clip(np.log2(np.maximum(foot * face.density, 1e-9)), 0, len(face.pyramid) - 1)
    l0 = np.floor(lod).astype(int)
    frac = (lod - l0)[:, None]
    rgb = np.zeros((u.size, 3))
    for L in np.unique(l0):
        sel = l0 == L
        # cv2.pyrDown centres texel i of level L + 1 on texel 2i of level L: x_L = x_0 / 2^L
        scale = 2.0**-L
        a = _sample_level(face.pyramid[L], tx[sel] * scale, ty[sel] * scale)
        if L + 1 < len(face.pyramid):
            b = _sample_level(face.pyramid[L + 1], tx[sel] * scale / 2, ty[sel] * scale / 2)
        else:
            b = a
        rgb[sel] = a * (1 - frac[sel]) + b * frac[sel]
    side = np.sign(n @ (C - face.origin)) or 1.0
    lam = AMBIENT + DIFFUSE * max(0.0, float(side * n @ LIGHT_DIRECTION))
    return rgb * lam


def render(scene: Scene, K, R, t, size, supersample: int = 2):
    """Render one view.

    K (3, 3), R (3, 3) world-to-camera, t (3,), size (w, h). Returns
    image (h, w, 3) uint8 RGB (the average of supersample² sub-samples per pixel),
    depth (h, w) float64 (camera-frame z at the pixel centre, inf where nothing is hit) and
    face_id (h, w) int32 (index into ``scene.faces`` at the pixel centre, -1 for background).
    """
    w, h = size
    s = int(supersample)
    K = np.asarray(K, float)
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    C = -R.T @ t
    M = R.T @ np.linalg.inv(K)
    zs, fs = cast(scene, K, R, t, size, s)
    rgb = np.empty((h * s, w * s, 3))
    rgb[:] = BACKGROUND_RGB
    J, I = np.meshgrid(np.arange(w * s), np.arange(h * s))
    for k, face in enumerate(scene.faces):
        sel = fs == k
        if not sel.any():
            continue
        u = (J[sel] + 0.5) / s - 0.5
        v = (I[sel] + 0.5) / s - 0.5
        rgb[sel] = _shade_face(face, C, M, K, u, v, zs[sel], s)
    img = rgb.reshape(h, s, w, s, 3).mean(axis=(1, 3))
    image = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    if s == 1:
        depth, face_id = zs, fs
    else:
        depth, face_id = cast(scene, K, R, t, size, 1)
    return image, depth, face_id


# --------------------------------------------------------------------------------------------
# The sample set on disk
# --------------------------------------------------------------------------------------------


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an (h, w, 3) uint8 RGB image as a PNG (compression 9), atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:  # pragma: no cover
        raise OutputError(f"could not encode {path.name}")
    _write_atomic(Path(path), buf.tobytes())


def generate(out_dir, seed: int = DEFAULT_SEED, n_views: int = DEFAULT_VIEWS, size=DEFAULT_SIZE,
             supersample: int = 2, quiet: bool = False) -> dict:
    """Render the sample set into ``out_dir``: view_00.png, ... and ground_truth.json.

    Returns the ground-truth dictionary that was written. Files are written to a temporary name
    and renamed, so an interrupted run leaves no half-written image.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"cannot create output folder {out}: {err}; choose another -o")
    t0 = time.perf_counter()
    scene = build_scene(seed)
    K = scaled_K(size)
    poses = camera_poses(np.random.default_rng([seed, 1]), n_views)
    if not quiet:
        print(f"scene built in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    gt = {
        "image_size": [int(size[0]), int(size[1])],
        "K": K.tolist(),
        "images": [],
        "generator": f"python -m pipeline.sample_scene -o {out_dir} --seed {seed} --views {n_views} "
        f"--size {size[0]}x{size[1]}",
        "seed": int(seed),
        "conventions": "x ~ K [R | t] X, R world-to-camera, center = -R^T t; pixel origin at the "
        "centre of the top-left pixel; world: box vertex at the origin, z up, metres",
    }
    for i, (R, t) in enumerate(poses):
        t1 = time.perf_counter()
        image, _, _ = render(scene, K, R, t, size, supersample)
        name = f"view_{i:02d}.png"
        write_png(out / name, image)
        gt["images"].append({"name": name, "R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist()})
        if not quiet:
            print(f"{name}: {time.perf_counter() - t1:.1f} s", file=sys.stderr)
    _write_atomic(out / "ground_truth.json", (json.dumps(gt, indent=2) + "\n").encode())
    if not quiet:
        print(f"total {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return gt


def _parse_size(text: str):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
    except ValueError:
        raise UsageError(f"bad --size {text!r}: give WIDTHxHEIGHT, e.g. 1024x768")
    return w, h


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.sample_scene",
        description="Render the sample calibration-box scene with exact ground truth.",
    )
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--views", type=int, default=DEFAULT_VIEWS)
    parser.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", help="WIDTHxHEIGHT")
    parser.add_argument("--supersample", type=int, default=2, help="sub-samples per pixel side")
    parser.add_argument("-q", "--quiet", action="store_true")
    args = parser.parse_args(argv)
    try:
        if args.views < 1:
            raise UsageError("--views must be at least 1")
        generate(args.output, args.seed, args.views, _parse_size(args.size), args.supersample, args.quiet)
    except SfmcalError as err:
        print(f"error: {user_message(err)}", file=sys.stderr)
        return exit_code(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
