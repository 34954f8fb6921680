"""Pinned final errors of both calibrators on synthetic streams (deterministic: same scans, same seed).

Tolerances are a fraction of the 0.015 deg a mis-reported yaw would add: a calibrator whose rotation
drifts by that much fails here. Values measured with the code of this commit; a change that moves them
must say why in its message and update them."""

from __future__ import annotations

import numpy as np
import pytest
from calib_synth import err_deg, run_stream
from scipy.spatial.transform import Rotation

PINS = {  # (calibrator, rpy, noise_m) -> final geodesic error, degrees
    ("wen2023", (4.0, 10.0, 6.0), 0.0): 0.01439,
    ("centreline", (4.0, 10.0, 6.0), 0.0): 0.00022,
    ("wen2023", (12.0, -3.0, 25.0), 0.0): 0.02154,
    ("centreline", (12.0, -3.0, 25.0), 0.0): 0.00046,
}
NOISY = {"wen2023": 0.00662, "centreline": 0.00120}  # 3 cm range noise, > 30 vehicles
TOL_DEG = 0.003


@pytest.mark.parametrize("key", list(PINS), ids=[f"{k[0]}-{k[1]}" for k in PINS])
def test_final_error_is_pinned(key):
    calibrator, rpy, noise = key
    r = run_stream(rpy, n_vehicles=8, noise_m=noise, calibrator=calibrator)
    assert r.final.ready
    assert r.final_err_deg() == pytest.approx(PINS[key], abs=TOL_DEG)
    # a 0.015 deg yaw bias on the reported rotation leaves the pinned band
    bias = Rotation.from_euler("z", 0.015, degrees=True).as_matrix()
    assert abs(err_deg(bias @ r.final.R, r.R_true[-1]) - PINS[key]) > TOL_DEG
    assert r.final.uncertainty_deg > 0 and np.isfinite(r.final.uncertainty_deg)


@pytest.mark.parametrize("calibrator", list(NOISY))
def test_straight_road_with_3cm_noise_is_pinned_and_the_default_within_0p01_deg(calibrator):
    r = run_stream((4.0, 10.0, 6.0), n_vehicles=30, noise_m=0.03, seed=3, headway_s=0.5, calibrator=calibrator)
    assert r.final.ready and r.final.vehicles_fitted >= 30
    assert r.final_err_deg() == pytest.approx(NOISY[calibrator], abs=TOL_DEG)
    if calibrator == "centreline":
        assert r.final_err_deg() <= 0.01  # issue 8: <= 0.01 deg after 30 vehicles with 3 cm noise
