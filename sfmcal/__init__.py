"""sfmcal — camera self-calibration by screw-transform manifolds (Manning & Dyer, UW-Madison TR 1482, 2003).

The library layer: pure geometry, arrays in and arrays out; no files and no images.

Public functions
----------------
fundamental_from_screw(K, R, theta, gamma) -> (3, 3)      Eq. 1 of the seed
modulus_manifold(P_i, P_j, kappa, theta) -> (..., 3)      Psi of §4.4
kruppa_manifold(F, kappa, theta, gamma) -> (..., 5)       Omega of §4.1
classify_motion(F=None, H=None) -> str                    Theorem 1 / Table 2
calibrate_cameras(cameras, image_size, method="surfit", seed=0) -> CalibrationResult   §4.3-4.4, §5
calibrate_tracks(tracks, image_size, method="surfit", seed=0) -> CalibrationResult   the whole path
incremental_projective_reconstruction(tracks, image_size) -> ProjectiveReconstruction   grown, released
"""

from sfmcal.calibrate import METHODS, CalibrationResult, Candidate, calibrate_cameras, calibrate_tracks
from sfmcal.errors import (ArgumentTypeError, CalibrationError, DegenerateError, InvalidArgumentError, NotEnoughDataError,
                           SfmcalError)
from sfmcal.incremental import incremental_projective_reconstruction
from sfmcal.manifolds import KruppaManifold, ModulusManifold, kruppa_manifold, modulus_manifold
from sfmcal.motion import classify_motion
from sfmcal.screw import fundamental_from_screw, screw_decomposition

__all__ = [
    "SfmcalError", "CalibrationError", "DegenerateError", "NotEnoughDataError", "InvalidArgumentError",
    "ArgumentTypeError",
    "fundamental_from_screw", "screw_decomposition",
    "modulus_manifold", "kruppa_manifold", "ModulusManifold", "KruppaManifold",
    "classify_motion",
    "calibrate_cameras", "calibrate_tracks", "CalibrationResult", "Candidate", "METHODS",
    "incremental_projective_reconstruction",
]
__version__ = "0.1.0"
