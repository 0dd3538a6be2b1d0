"""`rowpilot calibrate was`: circles driven at held wheel angles recover a known
sensor offset and gain (synthetic run on the kinematic bicycle of the simulator)."""

import math

import numpy as np
import pytest

from rowpilot.services.steering.ackermann import bicycle_from_right_wheel
from rowpilot.services.steering.calibrate import Sample, calibrate
from rowpilot.services.steering.core import WasCalibrationError
from rowpilot.sim.wheeled import bicycle_pose_step

L, B = 2.8, 1.6
TRUE_OFFSET, TRUE_GAIN = 1.2, 1.04  # true = gain * sensor + offset


def _drive(true_right_deg_list, noise_m=0.008, seed=1):
    rng = np.random.default_rng(seed)
    x, y, yaw = 0.0, 0.0, math.pi / 2
    t = 0.0
    out = []
    for true_right in true_right_deg_list:
        d = bicycle_from_right_wheel(true_right, L, B) if true_right != 0 else 0.0
        sensor = (true_right - TRUE_OFFSET) / TRUE_GAIN
        duration = 60.0 if true_right == 0 else 2 * math.pi * (L / math.tan(math.radians(abs(d)))) / 1.0 * 1.05
        for _ in range(int(duration * 10)):
            x, y, yaw = bicycle_pose_step(x, y, yaw, 1.0, d, L, 0.1)
            t += 0.1
            out.append(Sample(t, sensor + rng.normal(0, 0.05), x + rng.normal(0, noise_m), y + rng.normal(0, noise_m)))
        # a settle between stations: the wheel moving (not a held stretch)
        for k in range(10):
            t += 0.1
            out.append(Sample(t, sensor + 3 * (k + 1), x, y))
    return out


def test_recovers_offset_and_gain():
    samples = _drive([0.0, 30.0, 15.0, -15.0, -30.0])
    fit, stretches = calibrate(samples, wheelbase_m=L, kingpin_track_m=B, forward_m=0.0, left_m=0.0)
    assert len(stretches) == 5
    assert fit.calibration.zero_offset_deg == pytest.approx(TRUE_OFFSET, abs=0.1)
    assert fit.calibration.gain == pytest.approx(TRUE_GAIN, abs=0.01)
    assert fit.rms_residual_deg < 0.2


def test_refuses_a_guess():
    with pytest.raises(WasCalibrationError):
        calibrate(_drive([0.0, 5.0]), wheelbase_m=L, kingpin_track_m=B, forward_m=0.0, left_m=0.0)
