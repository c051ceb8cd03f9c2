"""The paper's two experiments in the lockstep mode (`formation launch --inproc`), with and without integral
action: the quadrotor model must show what the paper shows (issue 5's thresholds)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from launcher import paper_metrics as pm
from launcher.rundata import load_run

ROOT = Path(__file__).resolve().parents[1]
EXP1 = ROOT / "scenarios" / "exp1-static-square.toml"
EXP2 = ROOT / "scenarios" / "exp2-orbit.toml"
NO_INTEGRAL = ("control.zeta=0", "leader.ki=0")


def fly(out: Path, scenario: Path, overrides=()) -> dict:
    argv = [sys.executable, "-m", "launcher.cli", "launch", str(scenario), "--inproc", "--quiet", "--out", str(out)]
    for o in overrides:
        argv += ["--set", o]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("paper")
    plan = {"exp1": (EXP1, ()), "exp1-none": (EXP1, NO_INTEGRAL), "exp1-no-aw": (EXP1, ("control.anti_windup=false",)),
            "exp2": (EXP2, ()), "exp2-none": (EXP2, NO_INTEGRAL)}
    return {name: (fly(base / name, scen, ov), base / name) for name, (scen, ov) in plan.items()}


def alt(rep, vid):
    return rep["vehicles"][str(vid)]["altitude_error_final_m"]


def test_exp1_integral_action_rejects_the_thrust_errors(runs):
    rep, _ = runs["exp1"]
    assert rep["integral"] is True and rep["stability"]["converges"] is True
    assert all(alt(rep, v) < 0.03 for v in (2, 3, 4, 5)), rep["vehicles"]
    assert rep["formation_error_m"]["final"] < 0.05


def test_exp1_without_integral_the_disturbed_vehicles_climb_and_drag_the_others(runs):
    rep, d = runs["exp1-none"]
    assert rep["integral"] is False
    assert alt(rep, 2) > 0.15 and alt(rep, 3) > 0.15, rep["vehicles"]
    run = load_run(d)
    heights = {v: pm.mean_height_above_slot(run, v) for v in (2, 3, 4, 5)}
    assert all(h > 0.15 for h in heights.values()), heights  # everyone too high, not only 2 and 3


def test_exp1_anti_windup_settles_the_far_vehicle_sooner(runs):
    with_aw = pm.settle_time(load_run(runs["exp1"][1]), 4, until_s=20.0)
    without = pm.settle_time(load_run(runs["exp1-no-aw"][1]), 4, until_s=20.0)
    assert with_aw is not None and without is not None
    assert with_aw < without, (with_aw, without)


def test_exp2_integral_action_on_every_vehicle(runs):
    rep, _ = runs["exp2"]
    assert all(alt(rep, v) < 0.03 for v in (1, 2, 3, 4)), rep["vehicles"]


def test_exp2_without_integral_vehicle_3_sits_high_but_the_orbit_is_the_same(runs):
    rep, d = runs["exp2-none"]
    assert alt(rep, 3) > 0.10, rep["vehicles"]
    a, b = load_run(runs["exp2"][1]), load_run(d)
    # The orbit in the horizontal plane is about the same with and without integral action: over the second
    # period the followers' mean horizontal tracking errors differ by less than 0.1 m (they are 0.2-0.4 m in
    # both runs, mostly the body drag on the orbit speed, which the slow graph mode of eta = 0.42 resists weakly).
    for vid in (2, 3, 4):
        ea = pm.mean_horizontal_tracking_error(a, vid, 20.0, 40.0)
        eb = pm.mean_horizontal_tracking_error(b, vid, 20.0, 40.0)
        assert abs(ea - eb) < 0.10, (vid, ea, eb)
        assert ea < 0.5 and eb < 0.5
