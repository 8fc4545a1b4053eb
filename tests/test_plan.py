"""`jshear.plan`: seeds x run length for a target error, checked by running the plan."""

import numpy as np
import pytest

import jshear

PILOT = dict(delta=[0.05, 0.5], seeds=4, L=40, steps=1200, burn_in=200, n_blocks=10,
             progress=False)


@pytest.mark.heavy
def test_plan_reaches_its_target():
    pilot = jshear.sweep("meso", **PILOT)
    target = 0.4 * float(np.max(pilot.sem("stress")))
    p = jshear.plan(pilot, "stress", target_sem=target)
    assert p["seeds"] == 4 and p["steps"] > PILOT["steps"]
    # (1/0.4)^2 = 6.25 times the recorded steps.
    assert p["steps"] - 200 == pytest.approx(6.25 * 1000, rel=0.01)
    assert p["estimated_wall_s"] > 0
    run = jshear.sweep("meso", **dict(PILOT, **p["sweep_kwargs"]))
    achieved = float(np.max(run.sem("stress")))
    # A standard error estimated from 4 seeds x 10 blocks scatters by ~20 %.
    assert 0.6 * target < achieved < 1.4 * target, (achieved, target)
    by_seeds = jshear.plan(pilot, "stress", target_sem=target, duration=1200)
    assert by_seeds["seeds"] == int(np.ceil(4 * 6.25))


def test_plan_refuses_bad_input():
    pilot = jshear.sweep("meso", **dict(PILOT, seeds=2))
    with pytest.raises(ValueError, match=r"target_sem must be finite and in \(0"):
        jshear.plan(pilot, target_sem=0.0)
    with pytest.raises(ValueError, match="not both"):
        jshear.plan(pilot, target_sem=1e-3, seeds=4, duration=2000)
    with pytest.raises(ValueError, match="no record 'gap'"):
        jshear.plan(pilot, "gap", target_sem=1e-3)


def test_plan_of_a_pilot_better_than_its_target_records_something():
    # A target far above the pilot's error: the plan still records (it used to round
    # the run length down to the warm-up and divide by zero).
    pilot = jshear.sweep("meso", **PILOT)
    p = jshear.plan(pilot, "stress", target_sem=1e3 * float(np.max(pilot.sem("stress"))))
    assert p["steps"] > 200 and np.all(np.isfinite(p["predicted_sem"]))
    assert np.all(p["predicted_sem"] > np.asarray(pilot.sem("stress")))
