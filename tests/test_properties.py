"""Property tests of the library's public entry points on arbitrary input (issue 12, item 9).

``calibrate_tracks``, ``calibrate_cameras``, ``modulus_manifold``, ``kruppa_manifold`` and
``classify_motion`` are fed arbitrary shapes, NaN, infinities, huge and tiny values, wrong types:
the only exceptions that may come out are the documented ones — ValueError / TypeError (the
argument checks raise InvalidArgumentError / ArgumentTypeError, which are both, naming the
argument) and the project's own errors (:mod:`sfmcal.errors`: SfmcalError, CalibrationError,
DegenerateError). A result, when there is one, has the documented shape.

Derandomised (``derandomize=True``): every run draws the same examples, on any machine.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import sfmcal
from sfmcal.calibrate import calibrate_cameras, calibrate_tracks
from sfmcal.errors import ArgumentTypeError, InvalidArgumentError, SfmcalError
from sfmcal.manifolds import kruppa_manifold, modulus_manifold
from sfmcal.motion import classify_motion

DOCUMENTED = (ValueError, TypeError, SfmcalError)
FAST = settings(derandomize=True, deadline=None, max_examples=40,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SLOWER = settings(FAST, max_examples=15)

#: every float a caller might pass: NaN, +-inf, huge, tiny, subnormal, zero
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
wild = st.one_of(floats, st.sampled_from([0.0, -0.0, 1e308, -1e308, 1e-308, 5e-324, 1e-12, 1e12]))
#: values that are close to a real geometry's (so the checks pass and the core code runs)
tame = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=64)


def arrays(shape, elements=wild):
    return hnp.arrays(np.float64, shape, elements=elements)


any_shape = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)
#: what a caller might pass instead of an array
odd_objects = st.sampled_from([None, "tracks", b"xy", {"a": 1}, [1, [2, 3]], object(), 3, 2.5, [], [[]]])
image_sizes = st.one_of(
    st.tuples(st.integers(-5, 5000), st.integers(-5, 5000)),
    st.tuples(wild, wild),
    st.sampled_from([0, None, (640,), (640, 480, 3), "640x480", (True, 480), ((640, 480),), (640.0, np.nan)]),
)
methods = st.sampled_from(["surfit", "voting", "modulus-lm", "kruppa-voting", None, "", "SURFIT", 3])
seeds = st.one_of(st.integers(-3, 2**40), st.sampled_from([None, 1.5, "0", True, np.int64(3)]))


def only_documented(fn, *args, **kwargs):
    """Call ``fn``; the result, or None if it raised a documented exception. Anything else fails."""
    try:
        return fn(*args, **kwargs)
    except DOCUMENTED:
        return None


# ----------------------------------------------------------------------------- the argument checks (exact)


@pytest.mark.parametrize("kwargs, kind, name", [
    ({"image_size": 0}, ArgumentTypeError, "image_size"),
    ({"image_size": (-500, -500)}, InvalidArgumentError, "image_size"),
    ({"image_size": (640, np.inf)}, InvalidArgumentError, "image_size"),
    ({"method": None}, ArgumentTypeError, "method"),
    ({"method": "magic"}, InvalidArgumentError, "method"),
    ({"seed": -1}, InvalidArgumentError, "seed"),
    ({"seed": 0.5}, ArgumentTypeError, "seed"),
    ({"tracks": np.zeros((3, 10))}, InvalidArgumentError, "tracks"),
    ({"tracks": np.full((3, 10, 2), np.inf)}, InvalidArgumentError, "tracks"),
    ({"tracks": "abc"}, ArgumentTypeError, "tracks"),
    ({"critical_motion": "guess"}, InvalidArgumentError, "critical_motion"),
])
def test_calibrate_tracks_names_the_bad_argument(kwargs, kind, name):
    call = {"tracks": np.zeros((3, 10, 2)), "image_size": (640, 480), **kwargs}
    tracks = call.pop("tracks")
    with pytest.raises(kind) as e:
        calibrate_tracks(tracks, **call)
    assert name in str(e.value) and isinstance(e.value, (ValueError, TypeError))


@pytest.mark.parametrize("kwargs, kind, name", [
    ({"cameras": np.zeros((3, 3, 3))}, InvalidArgumentError, "cameras"),
    ({"cameras": np.full((3, 3, 4), np.inf)}, InvalidArgumentError, "cameras"),
    ({"image_size": (0, 480)}, InvalidArgumentError, "image_size"),
    ({"method": None}, ArgumentTypeError, "method"),
    ({"seed": -1}, InvalidArgumentError, "seed"),
    ({"points": np.zeros((3, 5))}, InvalidArgumentError, "points"),
])
def test_calibrate_cameras_names_the_bad_argument(kwargs, kind, name):
    call = {"cameras": np.zeros((3, 3, 4)), "image_size": (640, 480), **kwargs}
    cameras = call.pop("cameras")
    with pytest.raises(kind) as e:
        calibrate_cameras(cameras, **call)
    assert name in str(e.value)


def test_manifolds_and_motion_name_the_bad_argument():
    P = np.eye(3, 4)
    for call, name in [(lambda: modulus_manifold(np.eye(3), P, 0.5, 1.0), "P_i"),
                       (lambda: modulus_manifold(P, np.full((3, 4), np.inf), 0.5, 1.0), "P_j"),
                       (lambda: modulus_manifold(P, P, "a", 1.0), "kappa"),
                       (lambda: modulus_manifold(P, P, np.zeros(2), np.zeros(3)), "broadcast"),
                       (lambda: kruppa_manifold(np.eye(4), 0.5, 1.0, 0.0), "F"),
                       (lambda: kruppa_manifold(np.eye(3), 0.5, 1.0, None), "gamma"),
                       (lambda: classify_motion(F=np.ones(3)), "F"),
                       (lambda: classify_motion(H=np.full((3, 3), np.nan)), "H"),
                       (lambda: classify_motion(F=np.eye(3), image_size=(-1, 5)), "image_size")]:
        with pytest.raises((ValueError, TypeError)) as e:
            call()
        assert name in str(e.value)


# ----------------------------------------------------------------------------- arbitrary input (properties)


@FAST
@given(tracks=st.one_of(arrays(any_shape), odd_objects), image_size=image_sizes, method=methods, seed=seeds)
def test_calibrate_tracks_arbitrary_arguments(tracks, image_size, method, seed):
    only_documented(calibrate_tracks, tracks, image_size, method=method, seed=seed, bundle_adjust=False)


@SLOWER
@given(tracks=arrays(st.tuples(st.integers(2, 4), st.integers(0, 30), st.just(2)),
                     elements=st.one_of(tame, st.just(np.nan), wild)),
       method=st.sampled_from(["surfit", "kruppa-voting"]))
def test_calibrate_tracks_arbitrary_values_of_the_right_shape(tracks, method):
    res = only_documented(calibrate_tracks, tracks, (640, 480), method=method, seed=0)
    if res is not None:
        assert np.shape(res.K) == (3, 3)


@FAST
@given(cameras=st.one_of(arrays(any_shape), odd_objects), image_size=image_sizes, method=methods, seed=seeds)
def test_calibrate_cameras_arbitrary_arguments(cameras, image_size, method, seed):
    only_documented(calibrate_cameras, cameras, image_size, method=method, seed=seed, grid_size=8)


@SLOWER
@given(cameras=arrays(st.tuples(st.integers(0, 5), st.just(3), st.just(4)),
                      elements=st.one_of(tame, wild, st.just(np.nan))),
       method=st.sampled_from(["surfit", "modulus-lm"]))
def test_calibrate_cameras_arbitrary_values_of_the_right_shape(cameras, method):
    res = only_documented(calibrate_cameras, cameras, (640, 480), method=method, seed=0, grid_size=8)
    if res is not None:
        assert np.shape(res.K) == (3, 3)


@pytest.fixture(scope="module")
def scene_cameras():
    from sfmcal.synthetic import random_scene

    return random_scene(np.random.default_rng(5), 4, n_points=60, noise=0.0).cameras


@SLOWER
@given(scale=st.floats(1e-300, 1e300), k=st.integers(0, 47), value=st.one_of(wild, tame))
def test_calibrate_cameras_a_real_scene_scaled_and_spoilt(scene_cameras, scale, k, value):
    """Huge and tiny cameras (a scale is a valid projective camera) and one spoilt entry."""
    cams = scene_cameras * scale
    cams.reshape(-1)[k] = value
    res = only_documented(calibrate_cameras, cams, (640, 480), seed=0, grid_size=8)
    if res is not None:
        assert np.shape(res.K) == (3, 3)


params = st.one_of(wild, arrays(hnp.array_shapes(min_dims=0, max_dims=2, max_side=3)), odd_objects)


@FAST
@given(P_i=st.one_of(arrays(st.just((3, 4))), arrays(any_shape), odd_objects),
       P_j=st.one_of(arrays(st.just((3, 4)), elements=st.one_of(tame, wild)), odd_objects),
       kappa=params, theta=params)
def test_modulus_manifold_arbitrary_arguments(P_i, P_j, kappa, theta):
    a = only_documented(modulus_manifold, P_i, P_j, kappa, theta)
    if a is not None:
        assert np.shape(a) == np.broadcast_shapes(np.shape(kappa), np.shape(theta)) + (3,)


@FAST
@given(F=st.one_of(arrays(st.just((3, 3)), elements=st.one_of(tame, wild)), arrays(any_shape), odd_objects),
       kappa=params, theta=params, gamma=params)
def test_kruppa_manifold_arbitrary_arguments(F, kappa, theta, gamma):
    v = only_documented(kruppa_manifold, F, kappa, theta, gamma)
    if v is not None:
        assert np.shape(v) == np.broadcast_shapes(np.shape(kappa), np.shape(theta), np.shape(gamma)) + (5,)


@FAST
@given(M=st.one_of(arrays(st.just((3, 3)), elements=st.one_of(tame, wild)), arrays(any_shape), odd_objects),
       which=st.sampled_from(["F", "H", "both", "none"]), image_size=st.one_of(st.none(), image_sizes))
def test_classify_motion_arbitrary_arguments(M, which, image_size):
    kw = {"F": {"F": M}, "H": {"H": M}, "both": {"F": M, "H": M}, "none": {}}[which]
    cls = only_documented(classify_motion, image_size=image_size, **kw)
    if cls is not None:
        assert cls in ("no motion", "pure translation", "unifocal", "turntable", "transfocal", "general")


def test_the_public_names_are_the_ones_tested():
    assert sfmcal.calibrate_tracks is calibrate_tracks and sfmcal.classify_motion is classify_motion
    assert sfmcal.modulus_manifold is modulus_manifold and sfmcal.kruppa_manifold is kruppa_manifold
