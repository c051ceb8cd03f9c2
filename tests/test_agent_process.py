"""formation-agent as real processes: bad input -> exit 2 on one line; a fleet of agents + the real
formation-sim over UDP and Zenoh flown with send_command; SIGINT / SIGTERM -> hold or land, exit < 2 s."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from agent import wire
from agent.bus import ONE_AGENT_ZENOH_RUNTIME
from agent.clock import RunClock
from agent.command import send_command
from agent.mavlink_transport import open_transport
from bench.agent_flight import unit_environment
from bench.scale import hist_stats_ms
from sim.ports import free_udp_port
from tests.test_agent_fakepx4 import FakePX4

SCEN = """
name = "proc"
fleet = "{fleet}"
duration = 30.0
takeoff_altitude = 1.0
[control]
k = 1.4
gamma = 1.2
zeta = 0.15
rate_hz = 50
[formation]
centre = {{ type = "static", position = [0, 0, 0] }}
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [0.5, 0.0, 1.0]
start = [0.5, 0.0, 0.0]
[[vehicles]]
id = 3
slot = [-0.5, 0.0, 1.0]
start = [-0.5, 0.3, 0.0]
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
"""


@pytest.fixture
def fleet(tmp_path):
    name = f"p{uuid.uuid4().hex[:10]}"
    path = tmp_path / "proc.toml"
    path.write_text(SCEN.format(fleet=name))
    return name, str(path)


@pytest.fixture
def spawn():
    procs: list[subprocess.Popen] = []

    def start(args, **kw):
        p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, **kw)
        procs.append(p)
        return p

    yield start
    for p in procs:  # no process left behind, whatever happened
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=5)


def agent_cmd(path, vid, *extra):
    return [sys.executable, "-m", "agent.main", "--scenario", path, "--id", str(vid), *extra]


class Watcher:
    """Latest status per vehicle over Zenoh (the operator's view)."""

    def __init__(self, session, fleet):
        self.latest: dict[int, dict] = {}
        self.cv = threading.Condition()
        self.sub = session.declare_subscriber(f"formation/{fleet}/vehicle/*/status", self._on)

    def _on(self, sample):
        m = wire.decode_status(sample.payload.to_bytes())
        if m is not None:
            with self.cv:
                self.latest[m["id"]] = m
                self.cv.notify_all()

    def wait(self, pred, timeout_s):
        t_end = time.monotonic() + timeout_s
        with self.cv:
            while not pred(self.latest):
                left = t_end - time.monotonic()
                if left <= 0:
                    brief = {k: (v["phase"], v["mode"], v["failsafe"]) for k, v in self.latest.items()}
                    raise AssertionError(f"timeout; statuses: {brief}")
                self.cv.wait(min(left, 0.05))
            return dict(self.latest)


def zcfg():
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    c.insert_json5("scouting/multicast/interface", '"lo"')
    c.insert_json5("transport/shared_memory/enabled", "false")  # leaves nothing in /dev/shm, as agent.bus's
    return c


@pytest.mark.parametrize("argv,needle", [
    (["--scenario", "nope.toml", "--id", "2"], "no such file"),
    (["--scenario", "{path}", "--id", "42"], "no vehicle with id 42"),
    (["--scenario", "{path}", "--id", "x"], "invalid int value"),
    (["--scenario", "{path}", "--id", "2", "--mavlink", "udpin:nowhere"], "expected HOST:PORT"),
    (["--scenario", "{path}", "--id", "2", "--speed", "-1"], "speed must be"),
    (["--scenario", "{path}", "--id", "2", "--set", "control.gamma=-1"], "control.gamma"),
    (["--scenario", "{path}", "--id", "2", "--zenoh", "/nonexistent.json5"], "--zenoh"),
    (["--id", "2"], "required"),
    (["--scenario", "{path}", "--id", "2", "--id", "2"], "--id 2 given twice"),
    (["--scenario", "{path}", "--id", "2", "--id", "3", "--mavlink", "udpin:127.0.0.1:14540"], "one per --id"),
    (["--scenario", "{path}", "--id", "2", "--id", "3", "--zenoh", "a.json5"], "one per --id"),
])
def test_bad_input_is_one_line_and_exit_2(fleet, argv, needle):
    _, path = fleet
    r = subprocess.run([sys.executable, "-m", "agent.main", *[a.format(path=path) for a in argv]],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def run_fake_px4(port, stop, **kw):
    tr = open_transport(f"udpout:127.0.0.1:{port}")
    px = FakePX4(tr, **kw)
    clock = RunClock()

    def loop():
        while not stop.is_set():
            px.step(clock.now())
            time.sleep(0.004)
        tr.close()

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    return px, th


@pytest.mark.parametrize("sig,on_exit,mode", [(signal.SIGINT, "hold", "LOITER"), (signal.SIGTERM, "land", "LAND")])
def test_signal_hands_over_and_exits_within_2s(fleet, spawn, sig, on_exit, mode):
    name, path = fleet
    port = free_udp_port()
    stop = threading.Event()
    px, th = run_fake_px4(port, stop, sysid=2, start=(0.5, 0.0, 0.0))
    try:
        with zenoh.open(zcfg()) as s:
            w = Watcher(s, name)
            p = spawn(agent_cmd(path, 2, "--mavlink", f"udpin:127.0.0.1:{port}", "--on-exit", on_exit))
            w.wait(lambda st: st.get(2, {}).get("ready"), 10.0)
            r = send_command(name, "takeoff", expect=[2], zenoh_config=zcfg())
            assert r.missing == () and r.acked == {2: "ok"}
            w.wait(lambda st: st[2]["phase"] == "READY", 10.0)
            assert px.mode == "LOITER" and px.armed
            px.mode = "OFFBOARD"  # pretend it is flying the formation
            n_cmds = len(px.commands)
            t0 = time.monotonic()
            p.send_signal(sig)
            p.wait(timeout=5)
            dt = time.monotonic() - t0
            assert p.returncode == 0, p.stderr.read().decode()
            assert dt < 2.0
            assert px.mode == mode and len(px.commands) > n_cmds
            w.wait(lambda st: st[2]["phase"] in ("READY", "LANDING"), 1.0)
            # Its session closed: the liveliness token is gone.
            assert list(s.liveliness().get(f"formation/{name}/vehicle/2/alive", timeout=0.5)) == []
    finally:
        stop.set()
        th.join(timeout=2)


def _zenoh_runtimes(pid: int) -> set[str]:
    """The Zenoh runtimes that have threads in process pid (Zenoh names its threads <runtime>-<n>: rx-0, net-1)."""
    names = {(t / "comm").read_text().strip() for t in Path(f"/proc/{pid}/task").iterdir()}
    return {n.split("-")[0] for n in names if re.fullmatch(r"(app|acc|tx|rx|net)-\d+", n)}


@pytest.mark.parametrize("onboard", [False, True], ids=["Zenoh's default runtimes", "the onboard unit's"])
def test_the_onboard_unit_runs_zenoh_on_one_thread(fleet, spawn, onboard):
    """deploy/formation-agent@.service sets ZENOH_RUNTIME so that Zenoh's runtimes are one, "net" (a state received
    wakes one Zenoh thread, not two); the agent under it links, reports and stops as under Zenoh's defaults."""
    name, path = fleet
    port = free_udp_port()
    stop = threading.Event()
    px, th = run_fake_px4(port, stop, sysid=2, start=(0.5, 0.0, 0.0))
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    # One value for the unit and for the launcher's agents of one vehicle (launcher.launch.agent_environment)
    assert unit_environment("ZENOH_RUNTIME") == ONE_AGENT_ZENOH_RUNTIME
    if onboard:
        env["ZENOH_RUNTIME"] = unit_environment("ZENOH_RUNTIME")
    try:
        with zenoh.open(zcfg()) as s:
            w = Watcher(s, name)
            p = spawn(agent_cmd(path, 2, "--mavlink", f"udpin:127.0.0.1:{port}"), env=env)
            w.wait(lambda st: st.get(2, {}).get("ready"), 10.0)  # linked to this session: its rx side is running
            runtimes = _zenoh_runtimes(p.pid)
            if onboard:
                assert runtimes == {"net"}, runtimes
            else:
                assert {"rx", "net", "app"} <= runtimes, runtimes
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=5)
            assert p.returncode == 0, p.stderr.read().decode()
    finally:
        stop.set()
        th.join(timeout=2)


def test_one_process_of_two_agents_hands_both_over_and_exits_within_2s(fleet, spawn):
    """`--id 2 --id 3`: two agents in one process, each on its own PX4; SIGTERM hands both over at once (one
    shared wait for the acks, not one after the other) and closes both sessions."""
    name, path = fleet
    ports = {2: free_udp_port(), 3: free_udp_port()}
    stop = threading.Event()
    pxs = {vid: run_fake_px4(ports[vid], stop, sysid=vid, start=start) for vid, start in
           ((2, (0.5, 0.0, 0.0)), (3, (-0.5, 0.3, 0.0)))}
    try:
        with zenoh.open(zcfg()) as s:
            w = Watcher(s, name)
            p = spawn(agent_cmd(path, 2, "--id", "3", "--mavlink", f"udpin:127.0.0.1:{ports[2]}",
                                "--mavlink", f"udpin:127.0.0.1:{ports[3]}", "--on-exit", "land"))
            w.wait(lambda st: all(st.get(i, {}).get("ready") for i in (2, 3)), 10.0)
            r = send_command(name, "takeoff", expect=[2, 3], zenoh_config=zcfg())
            assert r.missing == () and r.acked == {2: "ok", 3: "ok"}
            w.wait(lambda st: all(st[i]["phase"] == "READY" for i in (2, 3)), 10.0)
            for px, _ in pxs.values():
                assert px.mode == "LOITER" and px.armed
                px.mode = "OFFBOARD"
            t0 = time.monotonic()
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=5)
            dt = time.monotonic() - t0
            assert p.returncode == 0, p.stderr.read().decode()
            assert dt < 2.0
            assert [px.mode for px, _ in pxs.values()] == ["LAND", "LAND"]
            for vid in (2, 3):
                assert list(s.liveliness().get(f"formation/{name}/vehicle/{vid}/alive", timeout=0.5)) == []
    finally:
        stop.set()
        for _, th in pxs.values():
            th.join(timeout=2)


@pytest.mark.parametrize("grouped,intake", [(False, "arrival"), (True, "arrival"), (False, "tick")],
                         ids=["an agent per process", "three agents in one process", "states taken at the tick"])
def test_fleet_with_real_formation_sim(fleet, spawn, grouped, intake):
    """Virtual leader + two followers (agents) + two formation-sim processes, all over UDP and Zenoh. Grouped, each
    child ticks after its parent in the process's round and uses the state that parent published in that round.
    With `[comms] state_intake = "tick"` the control loops take their parents' states from Zenoh themselves."""
    name, path = fleet
    if intake != "arrival":
        with open(path, "a") as f:
            f.write(f'[comms]\nstate_intake = "{intake}"\n')
    epoch, speed = time.time(), 1.0
    clock_args = ["--speed", str(speed), "--epoch", repr(epoch)]
    probe = {"env": dict(os.environ, FORMATION_PROBE="1")}  # e2e latency histograms in the statuses
    if not grouped:
        spawn(agent_cmd(path, 1, *clock_args), **probe)
    urls = {1: "udpin:127.0.0.1:9"}  # vehicle 1 is virtual: a grouped process takes one URL per --id, unused here
    for vid in (2, 3):
        pa, ps = free_udp_port(), free_udp_port()
        spawn([sys.executable, "-m", "sim.main", "--scenario", path, "--id", str(vid), "--bind",
               f"127.0.0.1:{ps}", "--remote", f"127.0.0.1:{pa}", *clock_args])
        urls[vid] = f"udpin:127.0.0.1:{pa}"
        if not grouped:
            spawn(agent_cmd(path, vid, "--mavlink", urls[vid], *clock_args), **probe)
    if grouped:
        spawn(agent_cmd(path, 1, "--id", "2", "--id", "3", *[a for vid in (1, 2, 3) for a in ("--mavlink", urls[vid])],
                        *clock_args), **probe)
    clock = RunClock(speed, epoch)
    with zenoh.open(zcfg()) as s:
        w = Watcher(s, name)
        w.wait(lambda st: all(st.get(i, {}).get("ready") for i in (1, 2, 3)), 15.0)
        r = send_command(name, "takeoff", expect=[1, 2, 3, 9], zenoh_config=zcfg(), clock=clock)
        assert r.missing == (9,) and r.acked == {1: "ok", 2: "ok", 3: "ok"}  # 9 does not exist
        w.wait(lambda st: all(st[i]["phase"] == "READY" for i in (1, 2, 3)), 20.0)
        r = send_command(name, "start", start_in_s=2.0, zenoh_config=zcfg(), clock=clock)
        assert set(r.acked) == {1, 2, 3} and r.missing == ()
        st = w.wait(lambda st: all(st[i]["phase"] == "FORMATION" for i in (1, 2, 3)), 10.0)
        assert all(st[i]["start_t"] == r.command.start_t for i in (1, 2, 3))
        st = w.wait(lambda st: st[3]["formation_t"] and st[3]["formation_t"] > 4.0, 8.0)  # fly a while
        for i in (2, 3):
            c = st[i]["comms"]
            assert c["parents"] == {"ok": 1, "stale": 0, "lost": 0} and c["rejected"] == {}
            # Taken at the tick, a state's age includes its wait for the tick: at most a period (20 ms) more.
            assert c["state_age_ms"]["p50"] < (10.0 if intake == "arrival" else 25.0), c
            assert st[i]["mode"] == "OFFBOARD" and st[i]["armed"] and st[i]["failsafe"] is None
            assert 45.0 < st[i]["loop"]["rate_hz"] < 55.0, st[i]["loop"]
        e2e_p50_ms = {i: hist_stats_ms(st[i]["probe"]["e2e"])["p50"] for i in (2, 3)}
        print("\nstatus 3:", st[3]["comms"], st[3]["loop"], "e2e p50 ms:", e2e_p50_ms)
        if grouped:  # the same round: a tick's time, not the 20 ms period that a state sent through the ring waits
            assert all(v < 3.0 for v in e2e_p50_ms.values()), e2e_p50_ms
        r = send_command(name, "land", zenoh_config=zcfg(), clock=clock)
        assert r.missing == ()
        w.wait(lambda st: all(st[i]["phase"] == "LANDED" for i in (1, 2, 3)), 20.0)


def test_link_against_formation_sim_process(fleet, spawn):
    """The MAVLink link alone against the real simulator: arm, takeoff, OFFBOARD, land."""
    from pymavlink.dialects.v20 import common as mav

    from agent.mavlink_link import AUTO_LAND, AUTO_LOITER, OFFBOARD, MavlinkLink
    from agent.mavlink_transport import UdpIn

    _, path = fleet
    agent_end = UdpIn("127.0.0.1", 0)
    ps = free_udp_port()
    spawn([sys.executable, "-m", "sim.main", "--scenario", path, "--id", "2", "--bind", f"127.0.0.1:{ps}",
           "--remote", f"127.0.0.1:{agent_end.port}"])
    clock = RunClock()
    link = MavlinkLink(agent_end, clock, sysid=2, origin=(0.0, 0.0, 0.0))

    def until(pred, timeout_s, stream=False):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            now = clock.now()
            link.poll(now)
            if stream:
                link.send_accel((0.0, 0.0, 0.0), now)
            if pred():
                return True
            time.sleep(0.01)
        raise AssertionError(f"timeout: mode {link.mode_name} armed {link.armed} landed {link.landed_state}")

    try:
        until(lambda: link.telemetry_ok(clock.now()), 10.0)
        assert link.target_system == 2
        assert link.p_world == pytest.approx((0.5, 0.0, 0.0), abs=0.05)  # the scenario's start, world ENU
        link.arm()
        until(lambda: link.armed, 3.0)
        link.takeoff(1.0)
        until(lambda: link.result(mav.MAV_CMD_NAV_TAKEOFF) is not None, 3.0)
        assert link.result(mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
        until(lambda: link.mode == AUTO_LOITER and link.in_air and link.last_hb_t > link.results[22][1], 15.0)
        assert link.p_world[2] == pytest.approx(1.0, abs=0.2)
        until(lambda: False if link.sent_setpoints < 30 else True, 2.0, stream=True)  # pre-stream
        link.set_mode(OFFBOARD)
        until(lambda: link.result(mav.MAV_CMD_DO_SET_MODE) is not None, 3.0, stream=True)
        assert link.result(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
        until(lambda: link.mode == OFFBOARD, 1.0, stream=True)
        link.land()
        until(lambda: link.mode == AUTO_LAND, 3.0)
        until(lambda: link.landed_state == 1, 20.0)
        assert link.p_world[2] == pytest.approx(0.0, abs=0.1)
    finally:
        link.close()


def _router_sessions(s) -> list[dict]:
    """The client sessions attached to the router session `s` (its admin space)."""
    for rep in s.get(f"@/{s.zid()}/router", timeout=2.0):
        if rep.ok is not None:
            return [x for x in json.loads(rep.ok.payload.to_string())["sessions"] if x["whatami"] == "client"]
    raise AssertionError("the router's admin space did not answer")


@pytest.mark.parametrize("own_files", [False, True], ids=["one config", "a config file each"])
def test_agents_of_one_process_share_one_session_unless_each_has_its_own_config(fleet, spawn, tmp_path,
                                                                              own_files):
    """`--id 1 --id 2 --id 3` on the scenario's [network]: one Zenoh session for the three (a sample for all of them
    crosses the network once, a sibling's state is delivered inside its put), seen as one client link at the
    router. With a `--zenoh` file each (a certificate per vehicle, docs/SECURITY.md), three sessions."""
    import socket

    from sim.ports import free_port

    name, path = fleet
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with open(path, "a") as f:
        f.write(f'[network]\nmode = "client"\nlisten = []\nconnect = ["{endpoint}"]\nmulticast = false\n')
    extra = []
    if own_files:
        for vid in (1, 2, 3):
            zf = tmp_path / f"z{vid}.json5"
            zf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                      "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
                                      "transport": {"shared_memory": {"enabled": False}}}))
            extra += ["--zenoh", str(zf)]
    rc = zenoh.Config()
    rc.insert_json5("mode", '"router"')
    rc.insert_json5("listen/endpoints", f'["{endpoint}"]')
    rc.insert_json5("scouting/multicast/enabled", "false")
    rc.insert_json5("adminspace/enabled", "true")
    rc.insert_json5("transport/shared_memory/enabled", "false")
    with zenoh.open(rc) as s:
        w = Watcher(s, name)
        spawn(agent_cmd(path, 1, "--id", "2", "--id", "3", *extra))
        w.wait(lambda st: all(i in st for i in (1, 2, 3)), 15.0)
        clients = _router_sessions(s)
        assert len(clients) == (3 if own_files else 1), clients
