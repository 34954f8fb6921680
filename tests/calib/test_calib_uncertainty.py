"""The default calibrator's uncertainty_deg is an honest error bound (issue 8): built from what it sees
(the road model's spread, its disagreement with the vehicles' own directions, the surface's standard error),
it covers the error where the estimate fails grossly without becoming a blanket large number where the
estimate is good. Deterministic runs (same scans, same seed); the bounds asserted are the physics of each
case, not the measured values."""

from __future__ import annotations

import numpy as np
from calib_synth import run_stream

ISSUE_TARGET_DEG = 0.05  # the accuracy issue 8 asks of every cell: a good straight's bound stays below it


def test_straight_synthetic_road_reports_a_small_bound_that_covers_its_error():
    r = run_stream((4.0, 10.0, 6.0), n_vehicles=8)
    assert r.final.ready
    err = r.final_err_deg()
    assert err <= r.final.uncertainty_deg <= ISSUE_TARGET_DEG
    # not a blanket number: the bound is within two orders of magnitude of the error it covers
    assert r.final.uncertainty_deg <= 100.0 * max(err, 1e-4)


def test_the_bound_shrinks_as_vehicles_accumulate():
    r = run_stream((4.0, 10.0, 6.0), n_vehicles=30, noise_m=0.03, seed=3, headway_s=0.5)
    unc = np.array([e.uncertainty_deg for e in r.estimates])
    ready = np.array([e.ready for e in r.estimates])
    fitted = np.array([e.vehicles_fitted for e in r.estimates])
    assert unc[ready & (fitted >= fitted.max() - 5)].max() < unc[ready & (fitted <= 6)].mean()
    assert r.final_err_deg() <= r.final.uncertainty_deg
