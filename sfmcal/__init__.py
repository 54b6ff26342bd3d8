"""sfmcal — camera self-calibration by screw-transform manifolds (Manning & Dyer, UW-Madison TR 1482, 2003).

The library layer: pure geometry, arrays in and arrays out; no files and no images.
The public functions are re-exported here.
"""

from sfmcal.errors import CalibrationError, DegenerateError, SfmcalError

__all__ = ["SfmcalError", "CalibrationError", "DegenerateError"]
__version__ = "0.1.0"
