"""roadcal's calibrators: they see scans (sensor frame) and nothing of the simulator or its truth."""

from calib.api import CalibConfigError, Calibrator, Diagnostics, Estimate, Scan
from calib.registry import available_calibrators, make_calibrator

__all__ = [
    "CalibConfigError",
    "Calibrator",
    "Diagnostics",
    "Estimate",
    "Scan",
    "available_calibrators",
    "make_calibrator",
]
