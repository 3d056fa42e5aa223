"""The comparison's marker errors for a result solved with a calibration refitted on
the trial (Plug-in Gait): predicted from that calibration, as the solver predicts them."""

from __future__ import annotations

import numpy as np

from flows.compare import marker_errors
from tasks.ik import solve_motion
from tests.generated import calibrated_pair
from tests.test_validate import make_capture


def test_marker_errors_use_the_refitted_calibration():
    ms, _, dynamic, calibration = calibrated_pair("plugin_gait_fullbody", seed=2, trial=2, trial_seconds=3.0)
    result = solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate, markerset=ms)
    assert result.parameters["trial_calibration"]["rounds"] > 0
    capture = make_capture(dynamic.markers_measured, list(dynamic.labels), rate=dynamic.rate)
    err = marker_errors(calibration, result, capture)
    per_frame = np.sqrt(np.nanmean(err**2, axis=1))
    np.testing.assert_allclose(per_frame, result.marker_rms, rtol=1e-9, atol=1e-12)
