"""Camera paths around the sample scene for the robustness corpus (:mod:`pipeline.experiments.corpus`).

Every path returns ``n`` poses ``[(R (3, 3), t (3,))]`` (R world-to-camera, ``x ~ K [R | t] X``,
centre ``C = -R^T t``) in the sample scene's world (:mod:`pipeline.sample_scene`: the box vertex
at the origin, z up, metres), looking at :data:`pipeline.sample_scene.TARGET` (jittered), at
about ``distance`` metres from it. ``distance`` is chosen by the caller from the focal length so
the scene fills a similar part of every image.

Path types (:data:`PATHS`):

``orbit``
    general motion: the sample set's own sampler (:func:`pipeline.sample_scene.camera_poses`):
    random azimuth 12-78°, elevation 18-58°, roll ±22°, 10-35° between consecutive views; the
    rotation axes spread widely.
``walkaround-level``
    a walk around the scene that keeps the camera level, like the Strecha sets: one camera
    height, one pitch, no roll, the yaw turning with the azimuth (a 45-80° sweep) and the
    distance varying ±6 %; pitch and roll get a hand-held jitter of :data:`LEVEL_JITTER_DEG`
    (standard deviation). The rotation axes are then nearly all vertical: a near-critical
    motion (Sturm 1997; exactly critical without the jitter).
``arc``
    a crane shot: the azimuth sweeps 40-70° while the elevation goes up and down (a sine of
    12-18° amplitude about 28-40°, 0.9-1.4 periods) and the roll turns between two values
    within ±12°.
``sideways``
    forward and sideways: the centres lie on a straight line that steps sideways ±18-28° of
    azimuth, climbs from 12-22° to 35-50° of elevation and comes 1.2x to 0.8x ``distance``
    closer, looking at a jittered target, roll ±8°.
"""

from __future__ import annotations

import numpy as np

from pipeline import sample_scene as ss

#: Standard deviation (degrees) of the pitch and roll of a level walk-around: a hand-held
#: camera kept level. Measured on the corpus generator: the rotation axes' second singular
#: value (sfmcal.stratified.rotation_axis_spread) is then about 0.03-0.1, as fountain-P11's 0.07.
LEVEL_JITTER_DEG = 0.5

#: Path types whose rotation axes are nearly all parallel (near-critical motion).
NEAR_CRITICAL = frozenset({"walkaround-level"})


def _dir(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) at azimuth ``az`` and elevation ``el`` (radians, (...,))."""
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def _pose(C: np.ndarray, R: np.ndarray):
    return R, -R @ C


def orbit(rng: np.random.Generator, n: int, distance: float) -> list:
    """General motion (the sample set's sampler) at 0.8-1.2x ``distance``; n poses."""
    return ss.camera_poses(rng, n, distance=(0.8 * distance, 1.2 * distance), min_baseline=0.3 * distance / 2.8)


def walkaround_level(rng: np.random.Generator, n: int, distance: float) -> list:
    """A level walk-around: fixed height and pitch, yaw turning, pitch/roll jitter; n poses."""
    el0 = np.deg2rad(rng.uniform(15, 35))
    sweep = rng.uniform(45, 80)
    az = np.deg2rad(rng.uniform(0, 90 - sweep) + np.linspace(0, sweep, n))
    r = distance * np.cos(el0) * (1 + rng.uniform(-0.06, 0.06, n))
    height = ss.TARGET[2] + distance * np.sin(el0)
    C = np.stack([ss.TARGET[0] + r * np.cos(az), ss.TARGET[1] + r * np.sin(az), np.full(n, height)], axis=1)
    yaw = az + np.pi + np.deg2rad(rng.uniform(-1, 1, n))  # towards the target, give or take
    pitch = el0 + np.deg2rad(rng.normal(0, LEVEL_JITTER_DEG, n))
    roll = np.deg2rad(rng.normal(0, LEVEL_JITTER_DEG, n))
    look = _dir(yaw, -pitch)
    return [_pose(C[k], ss.look_at(C[k], C[k] + look[k], roll[k])) for k in range(n)]


def arc(rng: np.random.Generator, n: int, distance: float) -> list:
    """A crane shot: azimuth sweep, elevation up and down, roll turning; n poses."""
    sweep = rng.uniform(40, 70)
    az = np.deg2rad(rng.uniform(0, 90 - sweep) + np.linspace(0, sweep, n))
    # up and down (a steady climb would turn every pair about one tilted axis)
    s = np.linspace(0, 1, n)
    el = np.deg2rad(rng.uniform(28, 40) + rng.uniform(12, 18) * np.sin(2 * np.pi * rng.uniform(0.9, 1.4) * s
                                                                      + rng.uniform(0, 2 * np.pi)))
    roll = np.deg2rad(np.linspace(rng.uniform(-12, 12), rng.uniform(-12, 12), n))
    d = distance * rng.uniform(0.9, 1.1, n)
    target = ss.TARGET + rng.uniform(-0.08, 0.08, (n, 3))
    C = target + d[:, None] * _dir(az, el)
    return [_pose(C[k], ss.look_at(C[k], target[k], roll[k])) for k in range(n)]


def sideways(rng: np.random.Generator, n: int, distance: float) -> list:
    """Forward and sideways along a straight line, climbing, looking at the scene; n poses."""
    az_c = rng.uniform(30, 60)
    step = rng.uniform(18, 28, 2) * np.array([-1, 1]) * rng.choice([-1, 1])
    C0 = ss.TARGET + 1.2 * distance * _dir(np.deg2rad(az_c + step[0]), np.deg2rad(rng.uniform(12, 22)))
    C1 = ss.TARGET + 0.8 * distance * _dir(np.deg2rad(az_c + step[1]), np.deg2rad(rng.uniform(35, 50)))
    s = np.linspace(0, 1, n)[:, None]
    C = (1 - s) * C0 + s * C1 + rng.normal(0, 0.02 * distance, (n, 3))
    target = ss.TARGET + rng.uniform(-0.1, 0.1, (n, 3))
    roll = np.deg2rad(rng.uniform(-8, 8, n))
    return [_pose(C[k], ss.look_at(C[k], target[k], roll[k])) for k in range(n)]


#: name -> path(rng, n, distance) -> [(R, t)]
PATHS = {"orbit": orbit, "walkaround-level": walkaround_level, "arc": arc, "sideways": sideways}


def camera_path(kind: str, rng: np.random.Generator, n: int, distance: float) -> list:
    """``n`` poses [(R (3, 3), t (3,))] of path type ``kind`` (one of :data:`PATHS`)."""
    if kind not in PATHS:
        raise ValueError(f"unknown camera path {kind!r}; choose one of {', '.join(PATHS)}")
    return PATHS[kind](rng, n, float(distance))
