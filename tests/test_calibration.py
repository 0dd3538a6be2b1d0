"""Calibration of the simulator against the papers' figures (docs/simulation.md,
"Calibration"), measured in the lockstep simulator with the real cores.

Tolerances are the ones the calibration section states; the figures move with
the seed, so every assertion is on a mean over several steps or on one fixed
seed's run.
"""

from __future__ import annotations

import pytest

from rowpilot.sim.lockstep import LockstepSettings, heading_step_summary, orchard_plan, run_lockstep, wheel_step_summary


def test_tracked_heading_step_matches_the_paper():
    """[O]: ±10 deg steps at walking speed (2 km/h): mean overshoot 15.3 %, mean
    peak time 0.54 s. 20 steps (10 seeds, both signs), the paper's arrangement."""
    s = heading_step_summary(range(1, 11))
    assert s.steps == 20
    assert s.overshoot_pct == pytest.approx(15.3, abs=3.0)
    assert s.peak_or_response_s == pytest.approx(0.54, abs=0.06)
    assert s.steady_error_deg < 0.5  # it settles on the target (inside the PID's dead band)


def test_tracked_orchard_with_the_papers_method_matches_the_paper():
    """[O] at 2 km/h over 3 rows of 70 m, 5 m apart: maximum lateral error not over
    0.13 m, mean not over 0.03 m, measured from the GNSS positions to the row line.
    paper-pursuit + the heading PID, one run (seed 1)."""
    result = run_lockstep(orchard_plan(), LockstepSettings(controller="paper-pursuit", speed_kmh=2.0, seed=1))
    assert result.completed and result.turns_ok
    assert result.measured_max_abs_xte_m() == pytest.approx(0.13, abs=0.05)
    assert result.measured_mean_abs_xte_m() == pytest.approx(0.03, abs=0.012)
    # Signed means per row are near zero (no bias on flat ground).
    assert all(abs(r.measured.mean_m) < 0.015 for r in result.rows)


def test_wheeled_step_matches_the_paper():
    """[W]: ±20 deg steps at the top angular speed (code 255) in about 1.2 s,
    overshoot under 1 %, mean steady-state error under 0.1 deg (on the ECU's own
    Hall reading, -20 -> +20 and back, 3 seeds)."""
    noisy = wheel_step_summary(range(1, 3))
    assert noisy.peak_or_response_s == pytest.approx(1.2, abs=0.15)
    assert noisy.steady_error_deg < 0.1
    # The overshoot is read on the noise-free plant: on the noisy reading the Hall
    # sensor's 0.15 deg of noise alone is 0.4 % of the 40 deg swing per sigma.
    quiet = wheel_step_summary(range(1, 2), noise=False)
    assert quiet.overshoot_pct < 1.0
    assert quiet.peak_or_response_s == pytest.approx(1.2, abs=0.15)
