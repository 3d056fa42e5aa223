"""The comparison's marker errors for a result solved with a calibration refitted on
the trial (Plug-in Gait): predicted from that calibration, as the solver predicts them."""

from __future__ import annotations

import numpy as np

from flows.compare import marker_errors
from schemas.markerset import load_markerset
from synthetic.session import SessionOptions, generate_trial
from tasks.ik import solve_motion
from tasks.skeleton import calibrate_skeleton
from tests.test_validate import make_capture


def test_marker_errors_use_the_refitted_calibration():
    ms = load_markerset("plugin_gait_fullbody")
    options = SessionOptions(occlusion=False, trial_seconds=3.0, static_seconds=1.0)
    static = generate_trial(ms, seed=2, index=0, options=options)
    dynamic = generate_trial(ms, seed=2, index=2, options=options)
    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    result = solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate, markerset=ms)
    assert result.parameters["trial_calibration"]["rounds"] > 0
    capture = make_capture(dynamic.markers_measured, list(dynamic.labels), rate=dynamic.rate)
    err = marker_errors(calibration, result, capture)
    per_frame = np.sqrt(np.nanmean(err**2, axis=1))
    np.testing.assert_allclose(per_frame, result.marker_rms, rtol=1e-9, atol=1e-12)
