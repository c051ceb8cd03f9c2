"""Scenario files: the schema, `--set` overrides, and every validation error as the user sees it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agent.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
EXP1 = ROOT / "scenarios" / "exp1-static-square.toml"
EXP2 = ROOT / "scenarios" / "exp2-orbit.toml"

BASE = """
name = "t"
duration = 10.0
[control]
gamma = 1.2
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [1.0, 0.0, 1.0]
[[edges]]
from = 1
to = 2
"""


def run_check(path, *extra):
    return subprocess.run([sys.executable, "-m", "launcher.cli", "check", str(path), *extra],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)


def test_paper_scenarios_load():
    s1 = load_scenario(EXP1)
    assert s1.ids == (1, 2, 3, 4, 5) and [(e.parent, e.child) for e in s1.edges] == [(1, 2), (2, 3), (3, 4), (4, 5),
                                                                                      (5, 2)]
    assert all(e.k == 1.4 for e in s1.edges) and s1.control.zeta == 0.15 and s1.limits.a_xy_max == 1.5
    assert s1.vehicle(2).disturbance.thrust_scale == 1.03 and s1.control.anti_windup == "both"
    s2 = load_scenario(EXP2)
    assert s2.formation.orbit.radius == 1.0 and s2.leader.ki == 0.3 and s2.vehicle(1).role == "leader"


def test_overrides():
    s = load_scenario(EXP1, ["control.zeta=0", "leader.ki=0", "vehicles.4.start=[0.0, 0.0, 0.0]",
                             "control.setpoint=accel", "control.anti_windup=false"])
    assert s.control.zeta == 0.0 and s.vehicle(4).start == (0.0, 0.0, 0.0)
    assert s.control.setpoint == "accel" and s.control.anti_windup == "none"
    with pytest.raises(ScenarioError, match="no vehicle with id 9"):
        load_scenario(EXP1, ["vehicles.9.start=[0,0,0]"])
    with pytest.raises(ScenarioError, match="expected key=value"):
        load_scenario(EXP1, ["control.zeta"])


@pytest.mark.parametrize("edit, message", [
    (lambda t: t + "bogus = 1\n", "bogus: unknown key"),
    (lambda t: t.replace("gamma = 1.2", "gamma = 1.2\ngamm = 3"), "control.gamm: unknown key"),
    (lambda t: t.replace("gamma = 1.2", "gamma = -1.2"), "control.gamma: must be > 0"),
    (lambda t: t.replace("gamma = 1.2", "gamma = 1.2\nzeta = -0.1"), "control.zeta: must be >= 0"),
    (lambda t: t.replace("id = 2", "id = 1"), "vehicles[1].id: duplicate id 1"),
    (lambda t: t.replace("id = 2\n", ""), "vehicles[1].id: missing"),
    (lambda t: t.replace("to = 2", "to = 7"), "edges[0].to: unknown vehicle 7"),
    (lambda t: t.replace("to = 2", "to = 2\nk = 0"), "edges[0].k: edge weight must be > 0"),
    (lambda t: t.replace("to = 2", "to = 2\nk = -1.0"), "edges[0].k: edge weight must be > 0"),
    (lambda t: t + '[[vehicles]]\nid = 3\nrole = "virtual"\n', "more than one virtual (1, 3)"),
    (lambda t: t + '[[vehicles]]\nid = 3\nrole = "leader"\n[[edges]]\nfrom = 3\nto = 2\n',
     "both a virtual leader and a leader"),
    (lambda t: t + "[[vehicles]]\nid = 3\n", "follower 3 has no parent"),
    (lambda t: t.replace('role = "virtual"', 'role = "captain"'), "vehicles[0].role: must be one of"),
    (lambda t: t + '[comms]\nstate_intake = "poll"\n', "comms.state_intake: must be one of"),
    (lambda t: t.replace("from = 1", "from = 2"), "edges[0].to: self-loop on vehicle 2"),
    (lambda t: t + "[[edges]]\nfrom = 2\nto = 1\n", "the virtual 1 takes no input"),
    (lambda t: t.replace("duration = 10.0", 'duration = "long"'), "duration: expected a number"),
    (lambda t: t.replace("slot = [1.0, 0.0, 1.0]", "slot = [1.0, 0.0]"), "vehicles[1].slot: expected a list of 3"),
    (lambda t: t.replace("[control]", "[control\n"), "not valid TOML"),
    (lambda t: t + '[network]\nlisten = ["unixsock-stream//tmp/' + "d" * 90 + '/{session}.sock"]\n',
     "a Unix socket's path must be 1..107 bytes with {session} expanded"),
    (lambda t: t + '[network]\nconnect = ["unixsock-stream//tmp/{session}.sock"]\n',
     "network.connect: {session} names this session's own socket"),
])
def test_validation_errors_as_the_user_sees_them(tmp_path, edit, message):
    f = tmp_path / "bad.toml"
    f.write_text(edit(BASE))
    r = run_check(f)
    assert r.returncode == 2, r
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert lines[0].startswith(f"formation: error: {f}:") and message in lines[0], lines[0]


def test_missing_file_and_bad_override(tmp_path):
    r = run_check(tmp_path / "nope.toml")
    assert r.returncode == 2 and r.stderr.strip() == f"formation: error: {tmp_path / 'nope.toml'}: no such file"
    r = run_check(EXP1, "--set", "vehicles.x.start=1")
    assert r.returncode == 2 and "'x' is not a vehicle id" in r.stderr and len(r.stderr.splitlines()) == 1


def test_parse_minimal_defaults():
    s = parse_scenario(BASE)
    assert s.fleet == "demo" and s.takeoff_altitude == 1.0 and s.control.rate_hz == 50.0
    assert s.stale_after_s == pytest.approx(0.06) and s.comms.lost_after == 0.5 and s.comms.lost_action == "hold"
    assert s.comms.state_intake == "arrival"
    assert parse_scenario(BASE + '[comms]\nstate_intake = "tick"\n').comms.state_intake == "tick"
    assert s.network.listen == ("tcp/127.0.0.1:0",) and s.network.multicast_interface == "lo"


def test_check_json_shape_and_exit_codes():
    r = run_check(EXP1, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"spanning_tree", "roots", "leader_reaches_all", "eigenvalues", "second_order", "third_order",
                        "configured"}
    assert out["spanning_tree"] and out["roots"] == [1] and out["leader_reaches_all"]
    assert len(out["eigenvalues"]) == 5 and all(len(e) == 2 for e in out["eigenvalues"])
    assert out["third_order"]["gamma_min"] == pytest.approx(0.459, abs=1e-3)
    assert out["third_order"]["zeta_max"] == pytest.approx(0.304, abs=1e-3)
    assert out["configured"] == {"gamma": 1.2, "zeta": 0.15, "converges": True}
    out2 = json.loads(run_check(EXP2, "--json").stdout)
    assert out2["third_order"]["gamma_min"] == pytest.approx(0.206, abs=1e-3)
    assert out2["third_order"]["zeta_max"] == pytest.approx(0.458, abs=1e-3)
    # Gains that cannot converge: exit 1 and the verdict says why.
    r = run_check(EXP1, "--set", "control.zeta=0.5")
    assert r.returncode == 1 and "zeta 0.5 >= zeta_max 0.3038 (Theorem 1)" in r.stdout
    r = run_check(EXP1, "--set", "control.gamma=0.3", "--set", "control.zeta=0", "--json")
    assert r.returncode == 1 and json.loads(r.stdout)["second_order"]["converges"] is False


def test_check_no_spanning_tree(tmp_path):
    f = tmp_path / "split.toml"
    f.write_text(BASE + "[[vehicles]]\nid = 3\n[[vehicles]]\nid = 4\n[[edges]]\nfrom = 3\nto = 4\n"
                 "[[edges]]\nfrom = 4\nto = 3\n")
    r = run_check(f, "--json")
    out = json.loads(r.stdout)
    assert r.returncode == 1 and out["spanning_tree"] is False and out["roots"] == []
    assert out["leader_reaches_all"] is False and out["configured"]["converges"] is False
    assert "no directed spanning tree" in run_check(f).stdout
