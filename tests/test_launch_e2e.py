"""End to end as a user runs it: `formation launch` multi-process (agents, sims, recorder as real processes,
Zenoh on loopback, MAVLink over UDP) and `--inproc`, judged from report.json; nothing left running."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.procutil import kill_all, pids_with

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "tests" / "scenarios" / "short-triangle.toml"


def launch(out: Path, *extra, timeout=240):
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "launch", str(SHORT), "--out", str(out), "--quiet",
                        *map(str, extra)], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    return r


@pytest.mark.slow
def test_multiprocess_short_formation_converges_and_cleans_up(tmp_path):
    out = tmp_path / "mp"
    marker = str(out / "scenario.toml")
    try:
        r = launch(out, "--speed", "3", "--port-offset", "200")
        assert r.returncode == 0, r.stderr
        rep = json.loads((out / "report.json").read_text())
        assert rep["scenario"] == "short-triangle" and rep["integral"] is True and rep["duration_s"] == 16.0
        assert rep["formation_error_m"]["final"] < 0.10
        assert rep["convergence_time_s"] is not None and rep["convergence_time_s"] < 14.0
        assert set(rep["vehicles"]) == {"2", "3"}
        for v in rep["vehicles"].values():
            assert v["altitude_error_final_m"] < 0.10 and v["failsafe"] is None
        assert rep["stability"]["converges"] is True
        assert rep["comms"]["rejected"] == 0
        # The loop's rate is counted on the run clock: 50 Hz at 3x (150 a wall second), not 16.7 or 150. At 3x the
        # three plain-kernel sims and two agents need most of 2 cores, and on a shared host that lends them less
        # (this VM at 19:29 on 2026-12-21: 47-48 Hz with the code of before and after that day) a few periods go.
        assert 45.0 <= rep["loop"]["rate_hz"] <= 50.5
        for name in ("xy.png", "altitude.png", "formation_error.png"):
            assert (out / "plots" / name).stat().st_size > 10_000
        assert (out / "log.mcap").stat().st_size > 50_000
        assert pids_with(marker) == []  # every child is gone when the launcher returns
    finally:
        kill_all(marker)


def test_inproc_short_formation_matches_closed_loop_expectations(tmp_path):
    out = tmp_path / "ip"
    r = launch(out, "--inproc")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["formation_error_m"]["final"] < 0.10 and rep["convergence_time_s"] is not None
    assert "formation error final" in r.stdout and "vehicle 2" in r.stdout


@pytest.mark.slow
def test_secure_launch_flies_over_mtls_through_the_fleet_router(tmp_path):
    keys = tmp_path / "keys"
    cli = [sys.executable, "-m", "launcher.cli", "keys"]
    subprocess.run(cli + ["init", str(keys)], cwd=ROOT, check=True, capture_output=True)
    for member in (["--vehicle", "1"], ["--vehicle", "2"], ["--vehicle", "3"], ["--operator"], ["--recorder"],
                   ["--router"]):
        subprocess.run(cli + ["issue", str(keys), *member], cwd=ROOT, check=True, capture_output=True)
    out = tmp_path / "sec"
    marker = str(out / "scenario.toml")
    try:
        r = launch(out, "--speed", "3", "--port-offset", "250", "--secure", keys)
        assert r.returncode == 0, r.stderr
        rep = json.loads((out / "report.json").read_text())
        assert rep["formation_error_m"]["final"] < 0.10 and rep["comms"]["rejected"] == 0
        from launcher.rundata import load_run

        run = load_run(out)  # the clock-offset pings pass the access control: offsets are measured
        offsets = [st["clock"]["offset_ms"].get(str(p)) for vid, p in ((2, 1), (3, 2)) for _, st in run.statuses[vid]
                   if st.get("phase") == "FORMATION"]
        assert offsets and all(o is not None and abs(o) < 20.0 for o in offsets), offsets[:5]
        configs = sorted(p.name for p in (out / "zenoh").iterdir())
        assert configs == ["agent-1.json5", "agent-2.json5", "agent-3.json5", "operator.json5", "recorder.json5",
                           "router.json5"]
        assert all((out / "zenoh" / c).stat().st_mode & 0o077 == 0 for c in configs)
        logs = "".join(p.read_text(errors="replace") for p in (out / "logs").iterdir())
        assert "PRIVATE KEY" not in logs and "PRIVATE KEY" not in r.stdout + r.stderr
    finally:
        kill_all(marker)


def test_secure_launch_without_keys_is_refused_before_anything_starts(tmp_path):
    out = tmp_path / "nokeys"
    r = launch(out, "--secure", tmp_path / "missing")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "keys missing" in r.stderr
    assert not (out / "log.mcap").exists() and not (out / "logs").exists()


@pytest.mark.slow
@pytest.mark.parametrize(("link", "endpoint"), [
    ((), "tcp/127.0.0.1:7717"), (("--zenoh-link", "unix"), "unixsock-stream//tmp/zenoh-formation/router-7717.sock")])
def test_router_launch_flies_with_every_session_a_client_of_one_router(tmp_path, link, endpoint):
    out = tmp_path / "rt"
    marker = str(out / "scenario.toml")
    try:
        r = launch(out, "--speed", "3", "--port-offset", "270", "--router", *link)
        assert r.returncode == 0, r.stderr
        rep = json.loads((out / "report.json").read_text())
        assert rep["formation_error_m"]["final"] < 0.10 and rep["comms"]["rejected"] == 0
        import tomllib

        net = tomllib.loads((out / "scenario.toml").read_text())["network"]  # the run folder says how it was wired
        assert net == {"mode": "client", "listen": [], "connect": [endpoint], "multicast": False}
        assert f"router ready {endpoint}" in (out / "logs" / "router.log").read_text()
        assert pids_with(marker) == []
        assert not Path("/tmp/zenoh-formation/router-7717.sock").exists()  # the router's socket went with it
    finally:
        kill_all(marker)


def _wiring(tmp_path, name: str, text: str = "", **kw) -> dict:
    """The [network] that prepare() writes into the run folder's scenario (nothing is started)."""
    import tomllib

    from launcher.launch import LaunchOptions, prepare

    src = tmp_path / f"{name}.toml"
    src.write_text(SHORT.read_text() + text)
    _, out = prepare(LaunchOptions(scenario=str(src), out=str(tmp_path / name), **kw))
    return tomllib.loads((out / "scenario.toml").read_text()).get("network", {})


def test_zenoh_link_unix_puts_each_session_of_a_run_on_its_own_unix_socket(tmp_path):
    from agent.scenario import LOCAL_LISTEN

    assert _wiring(tmp_path, "default") == {}  # the scenario's own defaults: TCP on loopback
    assert _wiring(tmp_path, "tcp", zenoh_link="tcp") == {}
    assert _wiring(tmp_path, "unix", zenoh_link="unix") == {"listen": [LOCAL_LISTEN]}
    own = '\n[network]\nlisten = ["tcp/127.0.0.1:0"]\nmulticast_interface = "lo"\n'  # a listen of its own stays
    assert _wiring(tmp_path, "own", own, zenoh_link="unix") == {"listen": ["tcp/127.0.0.1:0"],
                                                                "multicast_interface": "lo"}
    client = '\n[network]\nmode = "client"\nlisten = []\nconnect = ["tcp/10.0.0.1:7447"]\n'
    assert _wiring(tmp_path, "client", client, zenoh_link="unix")["connect"] == ["tcp/10.0.0.1:7447"]


@pytest.mark.parametrize("extra", [["--inproc"], ["--secure", "keys"]])
def test_router_with_inproc_or_secure_is_refused_in_one_line(tmp_path, extra):
    out = tmp_path / "no"
    r = launch(out, "--router", *extra)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--router" in r.stderr
    assert not (out / "logs").exists()


def _fly_in_formation(out: Path, *extra) -> None:
    """A real launch at 3x that exits 0 with the triangle converged and every vehicle at its altitude."""
    r = launch(out, "--speed", "3", *extra)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["formation_error_m"]["final"] < 0.10 and rep["convergence_time_s"] is not None
    for v in rep["vehicles"].values():
        assert v["altitude_error_final_m"] < 0.10 and v["failsafe"] is None


@pytest.mark.slow
def test_two_vehicles_in_one_sim_process_fly_the_same_formation(tmp_path):
    out = tmp_path / "k2"
    marker = str(out / "scenario.toml")
    try:
        _fly_in_formation(out, "--port-offset", "310", "--sims-per-process", "2")
        logs = sorted(p.name for p in (out / "logs").iterdir() if p.name.startswith("sim"))
        assert logs == ["sims-2-3.log"]  # one simulator process for both vehicles
        text = (out / "logs" / "sims-2-3.log").read_text()
        assert "vehicle 2 udp 127.0.0.1:14891 -> 127.0.0.1:14851" in text
        assert "vehicle 3 udp 127.0.0.1:14892 -> 127.0.0.1:14852" in text
        assert pids_with(marker) == []
    finally:
        kill_all(marker)


@pytest.mark.slow
def test_every_agent_in_one_process_flies_the_same_formation(tmp_path):
    """--agents-per-process: the agents of vehicles 1-3 in one formation-agent process (one Zenoh session, a
    MAVLink link each), a sim per vehicle: the same formation as one agent per process."""
    out = tmp_path / "a3"
    marker = str(out / "scenario.toml")
    try:
        _fly_in_formation(out, "--port-offset", "330", "--agents-per-process", "3")
        logs = sorted(p.name for p in (out / "logs").iterdir() if p.name.startswith("agent"))
        assert logs == ["agents-1-3.log"]  # one agent process for the three vehicles
        assert pids_with(marker) == []
    finally:
        kill_all(marker)


@pytest.mark.parametrize(("extra", "needle"), [(["--sims-per-process", "0"], "must be >= 1"),
                                               (["--sims-per-process", "2", "--inproc"], "--inproc has none"),
                                               (["--agents-per-process", "0"], "must be >= 1"),
                                               (["--agents-per-process", "3", "--inproc"], "--inproc has none"),
                                               (["--pin-cpus", "--inproc"], "--pin-cpus places the processes"),
                                               (["--zenoh-link", "tcp", "--inproc"], "--inproc has no network"),
                                               (["--zenoh-link", "unix", "--secure", "keys"], "TLS endpoints"),
                                               (["--zenoh-link", "udp"], "must be one of tcp, unix, got 'udp'")])
def test_process_placement_options_are_refused_in_one_line_when_they_cannot_apply(tmp_path, extra, needle):
    out = tmp_path / "no"
    r = launch(out, *extra)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
    assert not (out / "logs").exists()
