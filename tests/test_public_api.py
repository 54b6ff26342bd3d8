"""The names the issues promise, checked from outside the package (a fresh interpreter)."""

import inspect
import subprocess
import sys

import sfmcal

PROMISED = {
    "fundamental_from_screw": ["K", "R", "theta", "gamma"],
    "modulus_manifold": ["P_i", "P_j", "kappa", "theta"],
    "kruppa_manifold": ["F", "kappa", "theta", "gamma"],
    "classify_motion": ["F", "H"],
    "calibrate_cameras": ["cameras", "image_size", "method", "seed"],
    "calibrate_tracks": ["tracks", "image_size", "method", "seed"],
}


def test_promised_functions_have_the_promised_parameters():
    for name, params in PROMISED.items():
        fn = getattr(sfmcal, name)
        assert list(inspect.signature(fn).parameters)[: len(params)] == params, name


def test_importable_from_a_fresh_interpreter():
    code = "import sfmcal; print(','.join(n for n in %r if callable(getattr(sfmcal, n))))" % list(PROMISED)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out.split(",") == list(PROMISED)


def test_calibration_methods_and_result_fields():
    assert sfmcal.METHODS == ("surfit", "voting", "mcmc", "kruppa-voting", "kruppa-mcmc", "modulus-lm")
    fields = set(sfmcal.CalibrationResult.__dataclass_fields__)
    assert {"K", "plane_at_infinity", "candidates", "cameras", "timings"} <= fields
    for name in PROMISED:
        if name.startswith("calibrate"):
            sig = inspect.signature(getattr(sfmcal, name))
            assert sig.parameters["method"].default == "surfit" and sig.parameters["seed"].default == 0


def test_library_never_imports_the_application():
    code = "import sys, sfmcal, sfmcal.manifolds, sfmcal.motion; print(any(m.startswith('pipeline') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
