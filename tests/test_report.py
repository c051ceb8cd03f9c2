"""report.json from synthetic logs with closed-form answers (launcher/synthetic.py documents the trajectories)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launcher.check import analyse
from launcher.report import compute_report, write_report
from launcher.rundata import load_run
from launcher.synthetic import SyntheticRun, write_synthetic_run

DESIGN_KEYS = {"scenario", "integral", "duration_s", "formation_error_m", "convergence_time_s", "vehicles", "comms",
               "loop", "stability"}


def _closed_form(spec: SyntheticRun) -> dict:
    """The report's figures by integration of the closed forms (fine grid, independent of the report code)."""
    T, a, tau, b = spec.duration_s, spec.a_m, spec.tau_s, spec.b_m
    ft_last = np.linspace(T - 5.0, T, 200001)
    fe = np.hypot(b, a * np.exp(-ft_last / tau))
    return {"final": float(np.mean(fe)),
            "rms": math.sqrt(b * b + a * a * tau * (1.0 - math.exp(-2.0 * T / tau)) / (2.0 * T)),
            "max": math.hypot(a, b),
            "tracking_2": a * tau * (math.exp(-(T - 5.0) / tau) - math.exp(-T / tau)) / 5.0}


@pytest.fixture(scope="module")
def run_a(tmp_path_factory) -> tuple[Path, SyntheticRun]:
    spec = SyntheticRun()
    return write_synthetic_run(tmp_path_factory.mktemp("a"), spec), spec


def test_formation_error_and_convergence_match_closed_forms(run_a):
    d, spec = run_a
    rep = compute_report(d)
    cf = _closed_form(spec)
    fe = rep["formation_error_m"]
    assert fe["final"] == pytest.approx(cf["final"], abs=2e-6)  # 0.0400 m: b dominates at the end
    assert fe["max"] == pytest.approx(cf["max"], abs=1e-5)  # at ft = 0: hypot(a, b)
    assert fe["rms"] == pytest.approx(cf["rms"], rel=0.01)  # discrete mean at 50 Hz vs the integral
    # tau ln(a / sqrt(0.1^2 - b^2)) = 6.1658 s; the crossing is interpolated between 20 ms samples
    assert rep["convergence_time_s"] == pytest.approx(spec.convergence_time(), abs=2e-3)


def test_per_vehicle_errors_match_closed_forms(run_a):
    d, spec = run_a
    v = compute_report(d)["vehicles"]
    assert set(v) == {"2", "3"}  # the virtual leader has no body
    assert v["2"]["altitude_error_final_m"] == pytest.approx(0.0, abs=1e-9)
    assert v["2"]["tracking_error_final_m"] == pytest.approx(_closed_form(spec)["tracking_2"], rel=0.01)
    assert v["3"]["altitude_error_final_m"] == pytest.approx(spec.b_m, abs=1e-6)
    assert v["3"]["tracking_error_final_m"] == pytest.approx(spec.b_m, abs=1e-6)
    # vehicle 2 is saturated for the first 4 s of the 20 s phase
    assert v["2"]["saturated_fraction"] == pytest.approx(spec.sat_until_ft_s / spec.duration_s, abs=0.005)
    assert v["3"]["saturated_fraction"] == 0.0
    assert v["2"]["failsafe"] is None and v["3"]["failsafe"] == "offboard_loss"


def test_status_aggregates_and_contract_shape(run_a):
    d, spec = run_a
    rep = write_report(d)
    assert set(rep) == DESIGN_KEYS
    assert json.loads((d / "report.json").read_text()) == rep
    assert rep["scenario"] == "synthetic-a" and rep["integral"] is True and rep["duration_s"] == 20.0
    # p50s 0.6 / 0.7 ms -> median 0.65; worst p99 2 + 3; worst max 9 + 3; rejected 2 per vehicle
    assert rep["comms"] == {"state_age_ms": {"p50": 0.65, "p99": 5.0, "max": 12.0}, "rejected": 4}
    assert rep["loop"] == {"rate_hz": 50.0, "jitter_ms_p99": 1.5, "deadline_misses": 5}
    want = analyse(load_run(d).scenario)
    assert rep["stability"] == {"converges": want["configured"]["converges"],
                                "gamma_min": pytest.approx(want["third_order"]["gamma_min"], abs=1e-6),
                                "zeta_max": pytest.approx(want["third_order"]["zeta_max"], abs=1e-6)}


def test_constant_offset_above_threshold_never_converges(tmp_path):
    spec = SyntheticRun(b_m=0.25, zeta=0.0, name="b")
    rep = compute_report(write_synthetic_run(tmp_path, spec))
    assert rep["integral"] is False
    assert rep["convergence_time_s"] is None
    assert rep["formation_error_m"]["final"] == pytest.approx(_closed_form(spec)["final"], abs=2e-6)
    assert rep["vehicles"]["3"]["altitude_error_final_m"] == pytest.approx(0.25, abs=1e-6)


def test_recorded_virtual_leader_gives_the_same_answer(tmp_path):
    rep = compute_report(write_synthetic_run(tmp_path, SyntheticRun(publish_leader=True)))
    assert rep["formation_error_m"]["final"] == pytest.approx(_closed_form(SyntheticRun())["final"], abs=2e-6)
    assert rep["convergence_time_s"] == pytest.approx(SyntheticRun().convergence_time(), abs=2e-3)


def test_without_statuses_loop_figures_come_from_state_timestamps(tmp_path):
    d = write_synthetic_run(tmp_path, SyntheticRun())
    from launcher.logfile import LogWriter, read_log

    log = read_log(d / "log.mcap")
    w = LogWriter(d / "log.mcap")
    for m in log.messages:
        if not m.topic.endswith("/status"):
            w.write(m.topic, m.data, m.log_time_s, m.publish_time_s)
    w.close()
    rep = compute_report(d)
    assert rep["loop"]["rate_hz"] == pytest.approx(50.0, rel=1e-6)
    assert rep["loop"]["deadline_misses"] == 0
    assert rep["comms"]["state_age_ms"]["p50"] == pytest.approx(1.0, abs=1e-3)  # recorded 1 ms after t
    assert rep["vehicles"]["2"]["saturated_fraction"] is None


def test_truncated_log_still_reports_what_it_has(run_a, tmp_path):
    d, spec = run_a
    data = (d / "log.mcap").read_bytes()
    (tmp_path / "scenario.toml").write_bytes((d / "scenario.toml").read_bytes())
    (tmp_path / "log.mcap").write_bytes(data[: len(data) - 200])  # the footer and summary gone
    run = load_run(tmp_path)
    assert run.truncated
    rep = compute_report(tmp_path)
    assert rep["formation_error_m"]["final"] == pytest.approx(_closed_form(spec)["final"], abs=2e-6)


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], capture_output=True, text=True,
                          timeout=60)


def test_cli_prints_and_writes(run_a):
    d, spec = run_a
    r = _cli("report", str(d))
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["convergence_time_s"] == pytest.approx(spec.convergence_time(), abs=2e-3)
    assert json.loads((d / "report.json").read_text()) == rep


@pytest.mark.parametrize("damage", ["missing_dir", "missing_log", "garbage", "empty", "header_only"])
def test_cli_bad_log_is_one_line_and_exit_2(tmp_path, run_a, damage):
    d = tmp_path / "run"
    if damage != "missing_dir":
        d.mkdir()
        (d / "scenario.toml").write_bytes((run_a[0] / "scenario.toml").read_bytes())
    if damage == "garbage":
        (d / "log.mcap").write_bytes(b"this is not an mcap file\n" * 40)
    elif damage == "empty":
        (d / "log.mcap").write_bytes(b"")
    elif damage == "header_only":
        (d / "log.mcap").write_bytes((run_a[0] / "log.mcap").read_bytes()[:40])
    r = _cli("report", str(d))
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("formation report: error: "), r.stderr
    assert "Traceback" not in r.stderr
