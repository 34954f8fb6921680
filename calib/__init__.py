"""roadcal's calibrators: they see scans (sensor frame) and nothing of the simulator or its truth."""

from calib.api import CalibConfigError, Calibrator, Diagnostics, Estimate, Scan

__all__ = [
    "CalibConfigError",
    "Calibrator",
    "Diagnostics",
    "Estimate",
    "Scan",
    "available_calibrators",
    "make_calibrator",
]


def __getattr__(name: str):
    # The registry imports the calibrators (scipy, filterpy: ~1 s); load it on first use, so that the CLI can
    # know CalibConfigError without paying for it.
    if name in ("make_calibrator", "available_calibrators"):
        from calib import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'calib' has no attribute {name!r}")
