"""The agent on real Zenoh sessions (loopback): a follower fed by a scripted parent publisher computes
exactly the u_i of agent.controller from the same inputs; only parents' keys are heard; liveliness;
the lastcmd queryable used by late joiners."""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from agent import wire
from agent.bus import ZenohBus, alive_key, cmd_key, state_key
from agent.clock import ManualClock
from agent.command import make_command
from agent.controller import VehicleController
from agent.loop import Agent
from agent.mavlink_link import MavlinkLink
from agent.mavlink_transport import memory_pair
from agent.scenario import parse_scenario
from tests.test_agent_fakepx4 import FakePX4
from tests.test_agent_lockstep import SCENARIO


def cfg():
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    c.insert_json5("scouting/multicast/interface", '"lo"')
    c.insert_json5("transport/shared_memory/enabled", "false")  # leaves nothing in /dev/shm, as agent.bus's
    return c


def wait(pred, timeout_s=3.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.0005)
    return False


@pytest.fixture
def fleet_name():
    return f"t{uuid.uuid4().hex[:10]}"


def test_follower_over_zenoh_computes_the_controllers_u(fleet_name):
    sc = parse_scenario(SCENARIO.format(setpoint="accel").replace('fleet = "lockstep"', f'fleet = "{fleet_name}"'))
    clock = ManualClock(500.0)
    a_end, b_end = memory_pair()
    px = FakePX4(b_end, sysid=2, start=(1.0, 0.0, 0.0))
    link = MavlinkLink(a_end, clock, sysid=2)
    with zenoh.open(cfg()) as s_agent, zenoh.open(cfg()) as s_parent:
        bus = ZenohBus(s_agent, fleet_name, 2, [1], clock)
        agent = Agent(sc, 2, bus, clock, link, late_join=False)
        pub1 = s_parent.declare_publisher(state_key(fleet_name, 1))
        pub9 = s_parent.declare_publisher(state_key(fleet_name, 9))  # not a parent of 2
        cmd_pub = s_parent.declare_publisher(cmd_key(fleet_name))
        token = s_parent.liveliness().declare_token(alive_key(fleet_name, 1))
        assert wait(lambda: pub1.matching_status.matching and cmd_pub.matching_status.matching)
        assert not pub9.matching_status.matching  # the follower subscribes only to its parents
        enc1, enc9 = wire.StateEncoder(1), wire.StateEncoder(9)
        shadow = VehicleController(sc, 2)
        dt = 0.02
        compared, last_ctrl_t = [], None

        def parent_pv(t):  # a scripted parent: moving at a constant velocity, 1 m up
            return (0.3 * (t - 500.0), 0.1, 1.0), (0.3, 0.0, 0.0)

        def step():
            nonlocal last_ctrl_t
            clock.advance(dt)
            now = clock.now()
            px.step(now)
            p1, v1 = parent_pv(now)
            pub9.put(enc9.encode(now, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            pub1.put(enc1.encode(now, p1, v1, None, "FORMATION"))
            assert wait(lambda: len(bus._states) >= 1)  # delivered (signal, not a sleep)
            agent.tick(now)
            if agent.phase == "FORMATION" and agent.last_command is not None:
                d = 0.0 if last_ctrl_t is None else now - last_ctrl_t
                last_ctrl_t = now
                ref = shadow.update(now - agent.start_t, link.p_world, link.v_world, {1: (p1, v1)}, d)
                compared.append((agent.last_command, ref))

        for _ in range(10):
            step()
        cmd_pub.put(wire.encode_command(make_command("takeoff", clock.now())))
        for _ in range(200):
            step()
            if agent.phase == "READY":
                break
        assert agent.phase == "READY"
        cmd_pub.put(wire.encode_command(make_command("start", clock.now(), start_in_s=0.6)))
        for _ in range(150):
            step()
        assert agent.phase == "FORMATION" and len(compared) > 80
        for got, ref in compared:
            assert got.accel == pytest.approx(ref.accel, abs=1e-12)
            assert got.integral == pytest.approx(ref.integral, abs=1e-12)
        # The accel setpoints that reached the autopilot are those u_i, in NED.
        px.step(clock.now())  # let the autopilot read the last tick's setpoint
        last = px.setpoints[-1]
        u = compared[-1][0].accel
        assert (last.afx, last.afy, last.afz) == pytest.approx((u[1], u[0], -u[2]), abs=1e-5)
        st = agent.status(clock.now())
        assert st["comms"]["rejected"] == {} and st["comms"]["parents"] == {"ok": 1, "stale": 0, "lost": 0}
        assert agent.nb.accepted >= 300
        # Liveliness: the parent's token goes -> lost at once, lost_action applied.
        token.undeclare()
        assert wait(lambda: len(bus._alive) >= 1)
        agent.tick(clock.now())
        assert agent.nb.status_of(1, clock.now()) == "lost" and agent.degraded == "hold"
        bus.close()


def test_lastcmd_queryable_answers_late_joiners(fleet_name):
    clock = ManualClock(10.0)
    with zenoh.open(cfg()) as s1, zenoh.open(cfg()) as s2:
        b1 = ZenohBus(s1, fleet_name, 1, [], clock)
        b2 = ZenohBus(s2, fleet_name, 2, [1], clock)
        assert wait(lambda: any(alive for _, alive in b2._alive))  # discovered
        c = make_command("start", 10.0)
        b1.set_last_command(wire.encode_command(c))
        b2.set_last_command(b"mine")  # its own answer is not taken
        b2.request_last_commands()
        assert wait(lambda: b2.drain_last_commands()[1])
        replies, done = b2.drain_last_commands()
        assert done and [wire.decode_command(r, wire.Rejections()) for r in replies] == [c]
        b1.close()
        b2.close()


def test_zenoh_config_defaults_are_loopback(tmp_path):
    from agent.bus import zenoh_config
    from agent.scenario import Network

    c = zenoh_config(Network())
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(c.get_json("scouting/multicast/interface")) == "lo"
    assert json.loads(c.get_json("mode")) == "peer"
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    c2 = zenoh_config(Network(), str(f))
    assert json.loads(c2.get_json("mode")) == "client"


def test_sessions_on_unix_sockets_listen_each_on_its_own_and_find_each_other(fleet_name, tmp_path):
    """`[network] listen` with {session} in a Unix socket's path (what `formation launch` gives a run's processes):
    each config gets its own socket in a folder made for it (owner only), two peers find each other by multicast
    scouting on lo and exchange states over those sockets alone, and Zenoh removes the sockets at close."""
    from agent.bus import zenoh_config
    from agent.scenario import Network

    folder = tmp_path / "z"
    net = Network(listen=(f"unixsock-stream/{folder}/{{session}}.sock",))
    ca, cb = zenoh_config(net), zenoh_config(net)
    (ea,), (eb,) = json.loads(ca.get_json("listen/endpoints")), json.loads(cb.get_json("listen/endpoints"))
    assert ea != eb and "{session}" not in ea + eb and ea.startswith(f"unixsock-stream/{folder}/")
    assert folder.is_dir() and folder.stat().st_mode & 0o077 == 0
    got: list[bytes] = []
    with zenoh.open(ca) as a, zenoh.open(cb) as b:
        assert sorted(p.name for p in folder.glob("*.sock")) == sorted(Path(e).name for e in (ea, eb))
        sub = b.declare_subscriber(state_key(fleet_name, 1), lambda smp: got.append(smp.payload.to_bytes()))
        pub = a.declare_publisher(state_key(fleet_name, 1))
        assert wait(lambda: pub.matching_status.matching, 10.0)
        pub.put(b"over a unix socket")
        assert wait(lambda: got, 5.0)
        sub.undeclare()
    assert got == [b"over a unix socket"]
    assert list(folder.iterdir()) == []


def test_sockets_left_by_killed_processes_are_removed_and_live_ones_kept(tmp_path):
    """A session killed with SIGKILL leaves its socket and Zenoh's lock file. sweep_stale_sockets (the launcher,
    before a run and after its children stopped) takes those of gone processes that refuse connections, every
    session's of a process, and keeps one that still accepts or whose process exists."""
    import subprocess

    from agent.bus import sweep_stale_sockets

    def dead_pid() -> int:
        p = subprocess.Popen(["true"])
        p.wait()
        return p.pid

    def stale(name: str) -> None:  # bound, never listened on, closed: what a killed session leaves
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(tmp_path / name))
        s.close()
        (tmp_path / f"{name}.lock").touch()

    gone, killed, mine = dead_pid(), dead_pid(), os.getpid()
    stale(f"{gone}-0.sock")
    stale(f"{mine}-7.sock")
    stale(f"{killed}-0.sock")
    stale(f"{killed}-1.sock")
    live = socket.socket(socket.AF_UNIX)
    live.bind(str(tmp_path / f"{dead_pid()}-0.sock"))  # as a process in another pid namespace would have it
    live.listen()
    try:
        assert sweep_stale_sockets(str(tmp_path)) == 2 + 4  # gone's socket and lock, and killed's two of each
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left == sorted([f"{mine}-7.sock", f"{mine}-7.sock.lock", Path(live.getsockname()).name]), left
    finally:
        live.close()


def test_sessions_leave_no_shared_memory_behind(fleet_name):
    """Zenoh's shared-memory transport is off in our sessions: with it on (Zenoh's default), a put above 3 KB
    maps a 16 MiB pool into the sender (bench.scale's agents at 48 vehicles: 69 MB of RSS instead of 43, their
    probe's statuses being that large) and leaves a 1.25 MiB file in /dev/shm after both sessions have closed."""
    from agent.bus import zenoh_config
    from agent.scenario import Network
    from sim.ports import free_port

    def shm_files() -> set[str]:
        return {p.name for p in Path("/dev/shm").glob("*.zenoh")}

    assert json.loads(zenoh_config(Network()).get_json("transport/shared_memory/enabled")) is False
    before = shm_files()
    got: list[int] = []
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with zenoh.open(zenoh_config(Network(listen=(endpoint,), multicast=False))) as a:
        with zenoh.open(zenoh_config(Network(listen=(), connect=(endpoint,), multicast=False))) as b:
            sub = b.declare_subscriber(state_key(fleet_name, 1), lambda s: got.append(len(s.payload.to_bytes())))
            pub = a.declare_publisher(state_key(fleet_name, 1))
            assert wait(lambda: pub.matching_status.matching, 10.0)
            for _ in range(5):
                pub.put(bytes(8000))
            assert wait(lambda: len(got) == 5, 5.0), got
            sub.undeclare()
    assert got == [8000] * 5
    assert shm_files() - before == set()


def test_every_zenoh_config_we_ship_or_write_turns_shared_memory_off(tmp_path):
    from launcher import keys, secure
    from launcher.router import router_config

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    configs = {p.name: zenoh.Config.from_file(str(p)) for p in sorted(deploy.glob("*.json5"))}
    assert len(configs) == 3, configs
    configs["router_config()"] = router_config()
    keys.init_ca(tmp_path)
    for cn in (secure.ROUTER_CN, keys.vehicle_cn(1)):
        keys.issue(tmp_path, cn)
    for name, cfg in (("secure.router_config", secure.router_config(tmp_path, "f1", {1: ()}, 7447)),
                      ("secure.client_config", secure.client_config(tmp_path, keys.vehicle_cn(1), 7447))):
        configs[name] = zenoh.Config.from_file(str(secure.write_config(tmp_path / f"{name}.json5", cfg)))
    for name, cfg in configs.items():
        assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False, name


@pytest.mark.parametrize("intake", ["arrival", "tick"])
def test_state_intake_decides_who_takes_the_states_and_when_they_are_stamped(fleet_name, intake):
    """"arrival": a pump thread per parent stamps each state as it comes; "tick": no thread, the rings are emptied
    by drain_states and every sample is stamped with the drain's time. The bytes are the same either way."""
    clock = ManualClock(100.0)
    with zenoh.open(cfg()) as s_child, zenoh.open(cfg()) as s_parent:
        before = set(threading.enumerate())
        child = ZenohBus(s_child, fleet_name, 3, [1, 2], clock, state_intake=intake)
        pumps = sorted(t.name for t in set(threading.enumerate()) - before if t.name.startswith("state-"))
        try:
            pubs = {p: s_parent.declare_publisher(state_key(fleet_name, p)) for p in (1, 2)}
            assert wait(lambda: all(pub.matching_status.matching for pub in pubs.values()))
            sent = {p: wire.StateEncoder(p).encode(100.0, (float(p), 0.0, 1.0), (0.0, 0.0, 0.0)) for p in (1, 2)}
            for p, pub in pubs.items():
                pub.put(sent[p])
            if intake == "arrival":
                assert pumps == ["state-1", "state-2"]
                assert wait(lambda: len(child._states) == 2)  # taken as they came, before any tick
                clock.advance(0.015)  # a tick later
                got = child.drain_states()
                assert sorted(t for _, t, _ in got) == [100.0, 100.0]  # stamped when they came, not at the drain
            else:
                assert pumps == []
                assert child._states == []  # nothing leaves the rings before the control loop asks
                clock.advance(0.015)
                got = []
                assert wait(lambda: got.extend(child.drain_states()) or len(got) == 2)
                assert [t for _, t, _ in got] == [100.015, 100.015]  # the drain's time
            assert sorted((p, data) for p, _, data in got) == sorted(sent.items())
            assert child.drain_states() == []
        finally:
            child.close()


def test_state_intake_is_checked():
    with pytest.raises(ValueError, match="state_intake must be one of arrival, tick"):
        ZenohBus(None, "f", 1, [], ManualClock(0.0), state_intake="poll")


def test_a_drain_loses_nothing_that_a_zenoh_thread_appends_meanwhile():
    """The bus's inboxes are filled by Zenoh's threads and emptied by the control loop, their only consumer:
    drained while another thread appends, every item comes out once, in order."""
    from collections import deque

    from agent.bus import _drain

    q: deque = deque()
    n = 200_000
    started = threading.Event()

    def producer() -> None:
        started.set()
        for i in range(n):
            q.append(i)

    t = threading.Thread(target=producer)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # hand the GIL over as often as it goes: a racy drain would lose items
    try:
        t.start()
        started.wait()
        got = []
        while t.is_alive() or q:
            got += _drain(q)
        t.join()
    finally:
        sys.setswitchinterval(switch)
    assert got == list(range(n))
    assert _drain(q) == []
