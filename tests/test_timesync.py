"""Clock offsets between agents: the NTP-style estimator, the test-only offset injection, the status field,
and `start` refused (with a clear reason, surfaced by `formation cmd` and the launcher) beyond the bound."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from agent import wire
from agent.clock import ManualClock, OffsetEstimator, RunClock, clock_from_args
from agent.scenario import load_scenario
from launcher.sequence import RunAborted, Sequencer, StartRefused
from sim.ports import free_udp_port

ROOT = Path(__file__).resolve().parents[1]

SCEN = """
name = "timesync"
fleet = "{fleet}"
duration = 30.0
[comms]
max_clock_offset_ms = {bound}
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [1.0, 0.0, 1.0]
mavlink = "udpin:127.0.0.1:{port2}"
[[vehicles]]
id = 3
slot = [-1.0, 0.0, 1.0]
mavlink = "udpin:127.0.0.1:{port3}"
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
"""


# ------------------------------------------------------------------------------------------- estimator


def test_offset_estimator_symmetric_exchange_is_exact():
    est = OffsetEstimator()
    # remote = ours + 0.25; the request takes 2 ms each way
    est.add(t0=100.000, t1=100.002 + 0.25, t2=100.004)
    assert est.offset(100.004) == pytest.approx(0.25, abs=1e-12)
    assert est.rtt(100.004) == pytest.approx(0.004)


def test_offset_estimator_keeps_the_fastest_exchange_and_forgets_old_ones():
    est = OffsetEstimator(window=4, max_age_s=10.0)
    # a queued exchange: 30 ms out, 0 back -> its offset is 15 ms off; the fast one (1 ms) wins
    est.add(0.0, 0.030 - 0.1, 0.030)
    est.add(1.0, 1.0005 - 0.1, 1.001)
    est.add(2.0, 2.020 - 0.1, 2.020)
    assert est.offset(2.1) == pytest.approx(-0.1, abs=6e-4)
    assert est.rtt(2.1) == pytest.approx(0.001)
    assert est.offset(20.0) is None  # nothing newer than 10 s
    for t in range(10, 16):  # the window slides: only the last 4 remain
        est.add(float(t), t + 0.5 + 0.001, t + 0.002)
    assert est.count == 4 and est.offset(16.0) == pytest.approx(0.5, abs=1e-9)


def test_certain_offset_discounts_half_the_round_trip():
    est = OffsetEstimator()
    est.add(10.0, 10.1, 10.06)  # offset +70 ms measured over a 60 ms round trip: at least 40 ms
    assert est.certain_offset(10.1) == pytest.approx(0.040)
    loaded = OffsetEstimator()
    loaded.add(10.0, 10.035, 10.05)  # +10 ms offset estimate... from a lopsided 50 ms exchange
    loaded.add(18.0, 18.055, 18.08)  # +15 ms over 80 ms: the fastest (50 ms) one is kept
    assert loaded.offset(19.0) == pytest.approx(0.010) and loaded.certain_offset(19.0) == 0.0


def test_offset_estimator_ignores_nonsense():
    est = OffsetEstimator()
    est.add(1.0, 5.0, 0.5)  # reply before the request
    est.add(1.0, float("nan"), 1.1)
    assert est.offset(1.2) is None


def test_clock_offset_env_is_test_only_and_checked():
    c = clock_from_args(1.0, 1000.0, env={"FORMATION_CLOCK_OFFSET_S": "0.25"})
    ref = RunClock(1.0, 1000.0)
    assert c.now() - ref.now() == pytest.approx(0.25, abs=2e-3)
    assert clock_from_args(env={}).offset_s == 0.0
    with pytest.raises(ValueError, match="FORMATION_CLOCK_OFFSET_S"):
        clock_from_args(env={"FORMATION_CLOCK_OFFSET_S": "soon"})


# ------------------------------------------------------------------------------------------- the agent


def test_start_refused_beyond_the_bound_and_accepted_within(tmp_path):
    from agent.bus import MemoryHub
    from agent.loop import Agent

    path = tmp_path / "s.toml"
    path.write_text(SCEN.format(fleet="mem", bound=20.0, port2=1, port3=2))
    sc = load_scenario(path)
    clock = ManualClock(100.0)
    hub = MemoryHub("mem", clock)
    a = Agent(sc, 1, hub.bus(1, []), clock)  # the virtual leader: no parents, nothing to check
    assert a.clock_problem(100.0) is None and a.status(100.0)["clock"]["offset_ms"] == {}
    # A follower's decision, fed with exchanges by hand (MemoryBus clocks agree: offset 0).
    est = OffsetEstimator()
    est.add(100.0, 100.0005 + 0.035, 100.001)
    a.clock_est = {7: est}
    why = a.clock_problem(100.002)
    assert why is not None and "vehicle 7" in why and "+35.0 ms" in why and "20 ms" in why
    cmd = wire.Command("start", "c1", 100.0, start_t=103.0)
    a.handle_command(cmd, 100.002)
    assert a.ack == "c1" and a.ack_result.startswith("ignored: clock offset to vehicle 7 is +35.0 ms")
    assert a.start_t is None and a.phase.name == "IDLE"
    st = a.status(100.002)["clock"]
    assert st["offset_ms"]["7"] == pytest.approx(35.0, abs=0.01) and st["max_abs_offset_ms"] == pytest.approx(35.0)
    assert st["bound_ms"] == 20.0
    est.add(101.0, 101.0005 + 0.010, 101.001)  # a faster exchange now says 10 ms: within the bound
    est2 = OffsetEstimator()
    est2.add(101.0, 101.0001 + 0.010, 101.0002)
    a.clock_est = {7: est2}
    a.handle_command(wire.Command("start", "c2", 101.0, start_t=104.0), 101.001)
    assert a.ack_result == "ok" and a.start_t == 104.0


class _FakeFleet:
    def __init__(self, result: str):
        self.result = result
        self.t = 0.0

    def now(self):
        return self.t

    def advance(self, dt):
        self.t += dt

    def snapshot(self):
        return ({i: {"ack": "cid", "ack_result": self.result if i == 3 else "ok"} for i in (1, 2, 3)}, {})

    def send(self, cmd, **fields):
        return wire.Command(cmd, "cid", self.t, **fields)

    def resend(self, c):
        pass

    def problems(self):
        return []


def test_the_launcher_stops_on_a_refused_start(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SCEN.format(fleet="f", bound=20.0, port2=1, port3=2))
    seq = Sequencer(load_scenario(path), _FakeFleet("ignored: clock offset to vehicle 2 is +250.0 ms, beyond ..."))
    with pytest.raises(StartRefused, match="vehicle 3: ignored: clock offset to vehicle 2"):
        seq.command("start", start_t=1.0)
    assert issubclass(StartRefused, RunAborted)
    assert Sequencer(load_scenario(path), _FakeFleet("ok")).command("start", start_t=1.0).cid == "cid"


class _DeafFleet(_FakeFleet):
    """Vehicle 2 keeps reporting (its status is fresh) but never acks; vehicle 3's statuses stopped 8 s ago."""

    def snapshot(self):
        return ({1: {"ack": "cid", "t": self.t}, 2: {"ack": "old", "t": self.t - 0.3},
                 3: {"ack": "old", "t": self.t - 8.0 if self.t > 8.0 else 0.0}}, {})


def test_no_ack_names_the_silent_and_how_long_ago_they_were_heard(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SCEN.format(fleet="f", bound=20.0, port2=1, port3=2))
    seq = Sequencer(load_scenario(path), _DeafFleet("ok"))
    seq.fleet.t = 10.0
    with pytest.raises(RunAborted) as e:
        seq.command("takeoff")
    msg = str(e.value)
    assert msg.startswith("no ack of takeoff from vehicle(s) 2, 3 (their newest status 0.3-8.0 s old")
    assert "1 of 2 heard from in the last 2 s" in msg, msg


class _ChokedFleet(_FakeFleet):
    """Every status stops getting through at t = 10 (a saturated machine) and flows again, with the ack, at `back`."""

    def __init__(self, back: float):
        super().__init__("ok")
        self.back = back

    def snapshot(self):
        if self.t >= self.back:
            return ({i: {"ack": "cid", "t": self.t} for i in (1, 2, 3)}, {})
        return ({i: {"ack": "old", "t": min(self.t, 10.0)} for i in (1, 2, 3)}, {})


def test_tries_while_nobody_silent_is_heard_from_do_not_count(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SCEN.format(fleet="f", bound=20.0, port2=1, port3=2))
    seq = Sequencer(load_scenario(path), _ChokedFleet(back=22.0))
    seq.fleet.t = 10.0
    assert seq.command("takeoff").cid == "cid"  # 12 s without a status: more than 5 tries, and still acked
    assert seq.fleet.t >= 22.0
    seq = Sequencer(load_scenario(path), _ChokedFleet(back=1e9))
    seq.fleet.t = 10.0
    with pytest.raises(RunAborted, match=r"no ack of takeoff from vehicle\(s\) 1, 2, 3 \(their newest status"):
        seq.command("takeoff")
    assert 40.0 <= seq.fleet.t <= 47.0  # STALE_WAIT_MAX_S (30 s), then the 5 counted tries


# ------------------------------------------------------------------------------------------- processes


@pytest.mark.slow
def test_offset_process_is_measured_and_its_children_refuse_start(tmp_path):
    """Vehicle 1 (virtual leader) runs 250 ms ahead; 2 (its child) measures it and refuses `start`,
    3 (child of 2, same clock) measures ~0 and accepts. `formation cmd start` says so and exits 3."""
    import zenoh

    from agent.bus import zenoh_config

    fleet = f"ts{uuid.uuid4().hex[:8]}"
    path = tmp_path / "s.toml"
    path.write_text(SCEN.format(fleet=fleet, bound=20.0, port2=free_udp_port(), port3=free_udp_port()))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    env.pop("FORMATION_CLOCK_OFFSET_S", None)
    procs = []
    latest: dict[int, dict] = {}
    cv = threading.Condition()

    def on_status(sample):
        m = wire.decode_status(sample.payload.to_bytes())
        if m is not None:
            with cv:
                latest[m["id"]] = m
                cv.notify_all()

    try:
        for vid in (1, 2, 3):
            e = dict(env, FORMATION_CLOCK_OFFSET_S="0.25") if vid == 1 else env
            procs.append(subprocess.Popen([sys.executable, "-m", "agent.main", "--scenario", str(path), "--id",
                                           str(vid)], cwd=ROOT, env=e, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE, start_new_session=True))
        with zenoh.open(zenoh_config()) as s:
            sub = s.declare_subscriber(f"formation/{fleet}/vehicle/*/status", on_status)

            def measured(lt):
                c2 = (lt.get(2) or {}).get("clock", {}).get("offset_ms", {}).get("1")
                c3 = (lt.get(3) or {}).get("clock", {}).get("offset_ms", {}).get("2")
                return c2 is not None and c3 is not None

            deadline = time.monotonic() + 30.0
            with cv:
                while not measured(latest) and time.monotonic() < deadline:
                    cv.wait(0.1)
                snap = dict(latest)
            sub.undeclare()
        assert measured(snap), {k: v.get("clock") for k, v in snap.items()}
        off2 = snap[2]["clock"]["offset_ms"]["1"]
        off3 = snap[3]["clock"]["offset_ms"]["2"]
        print(f"measured offsets: 2 sees 1 at {off2:+.3f} ms (rtt {snap[2]['clock']['rtt_ms']['1']} ms), "
              f"3 sees 2 at {off3:+.3f} ms")
        assert off2 == pytest.approx(250.0, abs=5.0)
        assert abs(off3) < 5.0
        assert snap[1]["clock"]["offset_ms"] == {}

        r = subprocess.run([sys.executable, "-m", "launcher.cli", "cmd", "start", "--scenario", str(path),
                            "--expect", "1,2,3", "--timeout", "2"], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 3, (r.stdout, r.stderr)
        assert "1: ok" in r.stdout and "3: ok" in r.stdout, r.stdout
        assert ("vehicle 2 refused start: ignored: clock offset to vehicle 1 is +2" in r.stderr
                and "beyond comms.max_clock_offset_ms = 20 ms" in r.stderr), r.stderr
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
