"""Process faults on a flying fleet of real processes (sims, agents, recorder; Zenoh on loopback; MAVLink over UDP
through a tap that checks every setpoint): kill -9 of a follower's agent (its sim fails safe, its children apply
the neighbour policy, the restarted agent late-joins and the formation recovers), kill -9 of a sim (its agent
reports the autopilot lost, the others fly on), kill -9 of the recorder and of the launcher inside a real
`formation launch` (no orphans, the log reads back to <= 1 s before the kill)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from launcher.logfile import read_log
from launcher.sequence import Sequencer
from tests.netns import ProcFleet
from tests.procutil import describe, kill_all, pids_with, wait_for

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "tests" / "scenarios" / "short-triangle.toml"
SPEED = 2.0
HOLD_MODE = 0x03040000  # PX4 custom_mode of AUTO.LOITER (Hold) in the sim's HEARTBEAT

# 1 virtual; 2 follows 1; 3 follows only 2 (it loses every parent with 2); 4 follows 1 and 2 (it keeps one).
FLEET4 = """
name = "faults"
fleet = "{fleet}"
duration = 300.0
[control]
k = 1.4
gamma = 1.2
zeta = 0.15
[limits]
a_xy_max = 1.5
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [0.6, 0.0, 1.0]
start = [0.6, 0.0, 0.0]
[[vehicles]]
id = 3
slot = [0.0, 0.6, 1.0]
start = [0.0, 0.6, 0.0]
[[vehicles]]
id = 4
slot = [-0.6, 0.0, 1.0]
start = [-0.6, 0.0, 0.0]
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
[[edges]]
from = 1
to = 4
[[edges]]
from = 2
to = 4
"""


def fleet_text(template: str = FLEET4) -> str:
    return template.format(fleet=f"f{uuid.uuid4().hex[:10]}")


def fly_to_formation(fleet: ProcFleet, settle_below_m: float = 0.05) -> Sequencer:
    """ready -> takeoff -> READY -> start; returns once the formation error is below settle_below_m."""
    ids = fleet.sc.ids
    seq = Sequencer(fleet.sc, fleet)
    seq.wait_until("every agent ready", lambda s: all(s.get(i, {}).get("ready") for i in ids), 60.0)
    seq.command("takeoff")
    seq.wait_until("every vehicle READY", seq.all_in(ids, "READY"), 60.0)
    seq.command("start", start_t=fleet.now() + 1.0)
    seq.wait_until("FORMATION", seq.all_in(ids, "FORMATION"), 20.0)
    fleet.wait(f"formation error < {settle_below_m} m",
               lambda st, sa: (e := fleet.formation_error(sa)) is not None and e < settle_below_m, 40.0)
    return seq


def assert_setpoints_clean(fleet: ProcFleet) -> dict[int, int]:
    counts = {}
    for vid, tap in fleet.taps.items():
        with tap.lock:
            assert tap.bad_setpoints == [], f"vehicle {vid} sent bad setpoints: {tap.bad_setpoints[:5]}"
            counts[vid] = tap.setpoints
    return counts


def stays_below(fleet: ProcFleet, limit_m: float, hold_run_s: float, timeout_run_s: float) -> float:
    """Wait until the formation error is below limit_m and stays there for hold_run_s; the run time it went
    below (the start of that window)."""
    end = time.monotonic() + timeout_run_s / SPEED
    below_since = None
    while time.monotonic() < end:
        e = fleet.formation_error()
        now = fleet.now()
        if e is not None and e < limit_m:
            below_since = now if below_since is None else below_since
            if now - below_since >= hold_run_s:
                return below_since
        else:
            below_since = None
        time.sleep(0.02)
    raise AssertionError(f"formation error never stayed below {limit_m} m (last {fleet.formation_error()})")


@pytest.mark.slow
def test_follower_agent_kill_failsafe_neighbour_policy_and_late_rejoin(tmp_path):
    with ProcFleet(fleet_text(), tmp_path, speed=SPEED) as fleet:
        fly_to_formation(fleet)
        fleet.wait("4 s of formation", lambda st, sa: (st[2].get("formation_t") or 0) > 4.0, 20.0)

        # kill -9 the agent of follower 2 mid-formation
        t_kill = fleet.kill("agent-2")
        tap2 = fleet.taps[2]
        assert wait_for(lambda: tap2.failsafe_texts(t_kill), 3.0 / SPEED + 1.0), tap2.statustexts[-5:]
        t_fs, text = tap2.failsafe_texts(t_kill)[0]
        with tap2.lock:
            last_sp = tap2.last_setpoint_wall
            hold_seen = any(m == HOLD_MODE for t, m in tap2.modes if t >= t_kill)
        delay_run_s = (t_fs - last_sp) * SPEED
        print(f"\nsim 2 failsafe {delay_run_s:.3f} s (run) after its last setpoint: {text!r}")
        # 1.0-1.5 s; the tap stamps both datagrams in wall time on its own thread: a few ms of scheduling jitter
        # on this loaded 2-core machine (x SPEED in run time) is measurement error, hence the 0.02 s allowance
        assert 1.0 - 0.02 <= delay_run_s <= 1.5, delay_run_s
        assert "offboard lost" in text
        assert wait_for(lambda: any(m == HOLD_MODE for t, m in tap2.modes if t >= t_kill), 2.0) or hold_seen

        # its children: 3 has lost its only parent -> lost_action hold; 4 keeps parent 1 and flies on
        st, _ = fleet.wait("3 degraded, 4 down to one parent",
                           lambda st, sa: st[3].get("degraded") == "hold" and st[3].get("mode") == "AUTO.LOITER"
                           and st[4]["comms"]["parents"]["lost"] == 1, 3.0)
        assert st[3]["comms"]["parents"] == {"ok": 0, "stale": 0, "lost": 1}
        assert st[4]["comms"]["parents"] == {"ok": 1, "stale": 0, "lost": 1}
        assert st[4]["phase"] == "FORMATION" and st[4]["mode"] == "OFFBOARD" and st[4]["degraded"] is None
        e14 = fleet.formation_error(ids=(1, 4))
        assert e14 is not None and e14 < 0.1, e14
        fleet.advance(2.0)  # a while without vehicle 2

        # restart: same scenario, same id; it late-joins through the lastcmd queryable
        t_restart = fleet.now()
        fleet.start_agent(2)
        st, _ = fleet.wait("2 back in FORMATION and 3 rejoined",
                           lambda st, sa: st.get(2, {}).get("phase") == "FORMATION"
                           and st[2].get("mode") == "OFFBOARD" and st[2].get("t", 0) > t_restart
                           and st[3].get("degraded") is None and st[3].get("mode") == "OFFBOARD", 20.0)
        t_back = fleet.now() - t_restart
        t_below = stays_below(fleet, 0.05, hold_run_s=2.0, timeout_run_s=20.0)
        recovery_s = t_below - t_restart
        print(f"agent 2 back in FORMATION {t_back:.2f} s after restart; formation error < 0.05 m from "
              f"{recovery_s:.2f} s after restart")
        assert recovery_s <= 15.0
        st, _ = fleet.snapshot()
        assert st[2]["start_t"] == st[3]["start_t"] == st[4]["start_t"]  # the fleet's phase, the fleet's clock
        assert st[2]["last_cmd"]["cmd"] == "start"
        counts = assert_setpoints_clean(fleet)
        print("setpoints checked on the wire:", counts)
        assert all(n > 100 for n in counts.values())


@pytest.mark.slow
def test_sim_kill_agent_reports_autopilot_lost_and_others_fly_on(tmp_path):
    with ProcFleet(fleet_text(), tmp_path, speed=SPEED) as fleet:
        fly_to_formation(fleet)
        t_kill_run = fleet.now()
        fleet.kill("sim-3")  # 3 is a leaf: nobody depends on it
        st, _ = fleet.wait("agent 3 reports autopilot_lost",
                           lambda st, sa: st[3].get("failsafe") == "autopilot_lost", 5.0, poll_s=0.01)
        # the status t is the agent's clock when it noticed (or just after: status is sent at once on change)
        detect_s = st[3]["t"] - t_kill_run
        print(f"\nagent 3 reported autopilot_lost {detect_s:.3f} s (run) after its sim died")
        assert detect_s <= 1.5  # the heartbeat timeout, counted from the last heartbeat (<= 1 s before the kill)
        assert st[3]["ready"] is False
        with fleet.taps[3].lock:
            n3 = fleet.taps[3].setpoints
        fleet.advance(3.0)
        with fleet.taps[3].lock:
            assert fleet.taps[3].setpoints == n3  # it stopped commanding a silent autopilot
        st, _ = fleet.snapshot()
        for i in (2, 4):
            assert st[i]["phase"] == "FORMATION" and st[i]["mode"] == "OFFBOARD" and st[i]["failsafe"] is None
        e = fleet.formation_error(ids=(1, 2, 4))
        assert e is not None and e < 0.05, e
        assert fleet.children["agent-3"].alive()  # it reports, it does not crash
        assert_setpoints_clean(fleet)


def _launch(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "launcher.cli", "launch", str(SHORT), "--out", str(out),
                             "--quiet", "--speed", str(SPEED), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_formation_in_log(out: Path, timeout_s: float) -> None:
    """The recorder's log shows the formation phase (the launcher sent start and the vehicles fly)."""
    def flying() -> bool:
        try:
            log = read_log(out / "log.mcap")
        except Exception:
            return False
        return any(m.data.get("phase") == "FORMATION" for m in log.topic("/vehicle/3/status")[-5:])

    assert wait_for(flying, timeout_s, poll_s=0.5), "the run never reached FORMATION"


def run_clock_of(log):
    from agent.clock import RunClock

    meta = log.metadata["run"]
    return RunClock(float(meta["speed"]), float(meta["epoch"]))


def _last_state_t(out: Path) -> tuple[float, bool, int]:
    log = read_log(out / "log.mcap")
    ts = [m.data["t"] for vid in (1, 2, 3) for m in log.topic(f"/vehicle/{vid}/state")]
    return max(ts), log.truncated, len(ts)


@pytest.mark.slow
def test_recorder_kill_in_a_launch_aborts_lands_and_keeps_the_log(tmp_path):
    out = tmp_path / "rec"
    marker = str(out / "scenario.toml")
    p = _launch(out, "--port-offset", "310", "--zenoh-link", "unix")
    try:
        _wait_formation_in_log(out, 90.0)
        rec = [pid for pid in pids_with(marker) if "launcher.recorder" in Path(f"/proc/{pid}/cmdline").read_text()]
        assert len(rec) == 1
        signal_t = time.time()
        os.kill(rec[0], signal.SIGKILL)
        _, stderr = p.communicate(timeout=90)
        # the launcher notices, lands whoever listens, reports the dead recorder and exits 1; nothing is left
        assert p.returncode == 1 and "recorder exited" in stderr, stderr
        assert wait_for(lambda: not pids_with(marker), 10.0), pids_with(marker)
        # its Zenoh session's Unix socket died with it, unclosed: the launcher removed it
        assert list(Path("/tmp/zenoh-formation").glob(f"{rec[0]}-*")) == []
        last_t, truncated, n = _last_state_t(out)
        log = read_log(out / "log.mcap")
        kill_run_t = run_clock_of(log).now() - (time.time() - signal_t) * SPEED
        lost_run_s = kill_run_t - last_t
        print(f"\nrecorder SIGKILL: log truncated={truncated}, {n} states, last {lost_run_s:.2f} s (run) "
              f"= {lost_run_s / SPEED:.2f} s (wall) before the kill")
        assert truncated and n > 500
        assert lost_run_s / SPEED <= 1.0
    finally:
        p.kill()
        kill_all(marker)


@pytest.mark.slow
def test_launcher_kill_mid_formation_no_orphans_and_log_reads_back(tmp_path):
    out = tmp_path / "lk"
    marker = str(out / "scenario.toml")
    p = _launch(out, "--port-offset", "320", "--zenoh-link", "unix")
    try:
        _wait_formation_in_log(out, 90.0)
        run_pids = [p.pid, *pids_with(marker)]
        p.send_signal(signal.SIGKILL)
        t_kill = time.time()
        p.wait(timeout=10)
        assert wait_for(lambda: not pids_with(marker), 10.0), f"orphans: {describe(pids_with(marker))}"
        # the agents died by SIGKILL with it, their Unix sockets unclosed: the next launch's sweep removes them
        from agent.bus import sweep_stale_sockets

        left = [f for pid in run_pids for f in Path("/tmp/zenoh-formation").glob(f"{pid}-*")]
        assert left and sweep_stale_sockets() >= len(left)
        assert [f for pid in run_pids for f in Path("/tmp/zenoh-formation").glob(f"{pid}-*")] == []
        last_t, truncated, n = _last_state_t(out)
        log = read_log(out / "log.mcap")
        lost_wall_s = (run_clock_of(log).now() - (time.time() - t_kill) * SPEED - last_t) / SPEED
        print(f"\nlauncher SIGKILL: recorder finished the log (truncated={truncated}), {n} states, "
              f"last {lost_wall_s:.2f} s (wall) before the kill")
        assert n > 500 and lost_wall_s <= 1.0
        assert not (out / "report.json").exists()  # nobody pretended the run completed
    finally:
        p.kill()
        kill_all(marker)
