"""A whole fleet in lockstep (MemoryHub + the fake PX4 over memory transports, one manual clock):
takeoff -> formation -> land, late join, hold, goto. `Fleet` is reused by test_agent_neighbours."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent import wire
from agent.bus import MemoryHub
from agent.clock import ManualClock
from agent.command import make_command
from agent.loop import Agent
from agent.mavlink_link import MavlinkLink
from agent.mavlink_transport import memory_pair
from agent.scenario import load_scenario, parse_scenario
from tests.test_agent_fakepx4 import FakePX4

SCENARIO = """
name = "lockstep"
fleet = "lockstep"
duration = 30.0
takeoff_altitude = 1.0
[control]
k = 1.4
gamma = 1.2
zeta = 0.15
rate_hz = 50
setpoint = "{setpoint}"
[formation]
centre = {{ type = "waypoints", points = [[0, 0, 0, 0], [5, 0, 0, 0], [8, 1, 0, 0]] }}
[[vehicles]]
id = 1
role = "virtual"
[[vehicles]]
id = 2
slot = [0.5, 0.5, 1.0]
start = [1.0, 0.0, 0.0]
[[vehicles]]
id = 3
slot = [-0.5, 0.5, 1.0]
start = [-1.0, 1.0, 0.0]
origin = [-1.0, 1.0, 0.0]
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
"""


class Fleet:
    def __init__(self, setpoint="attitude", overrides=(), ids=None, t0=1000.0, scenario=None):
        self.sc = scenario or parse_scenario(SCENARIO.format(setpoint=setpoint), "lockstep.toml", list(overrides))
        self.clock = ManualClock(t0)
        self.hub = MemoryHub(self.sc.fleet, self.clock)
        self.dt = 1.0 / self.sc.control.rate_hz
        self.agents, self.px, self.buses = {}, {}, {}
        self.frozen: set[int] = set()  # agents not ticked (a frozen process)
        for v in self.sc.vehicles:
            if ids is None or v.id in ids:
                self.add(v.id)

    def add(self, vid, late_join=True):
        v = self.sc.vehicle(vid)
        link = None
        if v.role != "virtual":
            a, b = memory_pair()
            # The fake PX4 lives in its local NED frame: world = origin + local.
            start_local = tuple(s - o for s, o in zip(v.start, v.origin, strict=True))
            self.px[vid] = FakePX4(b, sysid=vid, start=start_local, hover_thrust=self.sc.hover_thrust(vid))
            link = MavlinkLink(a, self.clock, sysid=vid, origin=v.origin)
        self.buses[vid] = self.hub.bus(vid, [e.parent for e in self.sc.parents(vid)])
        self.agents[vid] = Agent(self.sc, vid, self.buses[vid], self.clock, link, late_join=late_join)
        return self.agents[vid]

    def step(self):
        self.clock.advance(self.dt)
        now = self.clock.now()
        for p in self.px.values():
            p.step(now)
        for vid, a in self.agents.items():
            if vid not in self.frozen:
                a.tick(now)

    def run(self, seconds):
        for _ in range(int(round(seconds / self.dt))):
            self.step()

    def run_until(self, pred, seconds):
        for _ in range(int(round(seconds / self.dt))):
            self.step()
            if pred():
                return True
        raise AssertionError(f"condition not met within {seconds} s")

    def cmd(self, name, **kw):
        c = make_command(name, self.clock.now(), **kw)
        self.hub.publish_command(wire.encode_command(c))
        return c

    def phases(self):
        return {vid: str(a.phase) for vid, a in self.agents.items()}

    def fly_to_formation(self, settle_s=6.0):
        self.run(0.5)
        self.cmd("takeoff")
        self.run_until(lambda: all(p == "READY" for p in self.phases().values()), 10.0)
        self.cmd("start", start_in_s=1.5)
        self.run_until(lambda: all(p == "FORMATION" for p in self.phases().values()), 4.0)
        self.run(settle_s)

    def tracking_error(self, vid):
        a = self.agents[vid]
        pd = a.plan.desired(vid, self.clock.now() - a.start_t)[0]
        p = a.link.p_world
        return sum((p[k] - pd[k]) ** 2 for k in range(3)) ** 0.5


@pytest.mark.parametrize("setpoint", ["attitude", "accel"])
def test_takeoff_formation_land(setpoint):
    f = Fleet(setpoint)
    f.run(0.5)
    assert all(a.ready(f.clock.now()) for a in f.agents.values())
    c = f.cmd("takeoff")
    f.run(0.1)
    assert {vid: a.ack for vid, a in f.agents.items()} == {1: c.cid, 2: c.cid, 3: c.cid}
    f.run_until(lambda: all(p == "READY" for p in f.phases().values()), 10.0)
    assert f.px[2].armed and f.px[2].mode == "LOITER" and f.px[2].p[2] > 0.9
    start = f.cmd("start", start_in_s=1.5)
    f.run(1.0)
    assert f.phases() == {1: "READY", 2: "READY", 3: "READY"}  # nobody starts before start_t
    assert len(f.px[2].setpoints) > 10  # pre-streaming
    f.run_until(lambda: all(p == "FORMATION" for p in f.phases().values()), 2.0)
    assert f.clock.now() - start.start_t < 0.2
    assert f.px[2].mode == "OFFBOARD" and f.px[3].mode == "OFFBOARD"
    f.run(12.0)  # the centre moved 1 m along x at 5-8 s; 4 s to settle
    for vid in (2, 3):
        assert f.tracking_error(vid) < 0.05, vid
    p2, p3 = f.agents[2].link.p_world, f.agents[3].link.p_world
    assert p3[0] - p2[0] == pytest.approx(-1.0, abs=0.05) and p3[1] - p2[1] == pytest.approx(0.0, abs=0.05)
    st = f.agents[3].status(f.clock.now())
    assert st["phase"] == "FORMATION" and st["ready"] and st["mode"] == "OFFBOARD" and st["armed"]
    assert st["comms"]["parents"] == {"ok": 1, "stale": 0, "lost": 0} and st["comms"]["rejected"] == {}
    assert st["formation_t"] == pytest.approx(f.clock.now() - start.start_t)
    f.cmd("land")
    f.run_until(lambda: all(p == "LANDED" for p in f.phases().values()), 10.0)
    assert not f.px[2].armed and f.px[2].p[2] == 0.0


def test_statuses_are_published_at_2_hz_and_after_a_command():
    f = Fleet()
    seen = []
    f.hub.taps.append(lambda key, data: key.endswith("/3/status") and seen.append(wire.decode_status(data)))
    f.run(2.0)
    assert 4 <= len(seen) <= 5
    f.cmd("takeoff")
    f.step()
    assert seen[-1]["ack_result"] == "ok" and seen[-1]["phase"] == "TAKEOFF"


def test_hold_goes_to_loiter_and_a_new_start_rejoins():
    f = Fleet()
    f.fly_to_formation(settle_s=1.0)
    f.cmd("hold")
    f.run(0.3)
    assert f.phases() == {1: "READY", 2: "READY", 3: "READY"}
    assert f.px[2].mode == "LOITER" and f.px[3].mode == "LOITER"
    f.cmd("start", start_in_s=1.0)
    f.run_until(lambda: all(p == "FORMATION" for p in f.phases().values()), 3.0)
    assert f.px[2].mode == "OFFBOARD"


def test_ignored_commands_are_acked_with_the_reason():
    f = Fleet()
    f.run(0.2)
    f.cmd("land")
    f.run(0.1)
    assert f.agents[2].ack_result == "ignored: IDLE" and f.agents[2].phase == "IDLE"
    f.cmd("goto", target=(1, 2, 0))
    f.run(0.1)
    assert f.agents[2].ack_result.startswith("ignored") and f.agents[1].ack_result == "ok"
    c = f.cmd("takeoff", to=[3])
    f.run(0.1)
    assert f.agents[3].ack == c.cid and f.agents[2].ack != c.cid and f.agents[2].phase == "IDLE"


def test_goto_moves_the_virtual_leader_minimum_jerk():
    f = Fleet(ids=[1])
    f.run(0.2)
    states = []
    f.hub.taps.append(lambda key, data: key.endswith("/1/state") and states.append(data))
    f.cmd("goto", target=(2.0, 0.0, 1.0), duration=4.0)
    f.run(2.0)
    v = wire.StateValidator()
    mid = v.decode(1, states[-1])
    assert mid.p == pytest.approx((1.0, 0.0, 0.5), abs=0.02)  # min-jerk is half way at half time
    assert mid.vel[0] == pytest.approx(1.875 * 2.0 / 4.0, abs=0.02)  # its peak speed 1.875 d / T
    f.run(2.5)
    end = v.decode(1, states[-1])
    assert end.p == pytest.approx((2.0, 0.0, 1.0), abs=1e-9) and end.vel == (0.0, 0.0, 0.0)


def test_a_virtual_leader_lands_where_the_formation_took_it():
    """Landing, the virtual leader's state stays where its plan had brought it; it used to jump back to the plan's
    start, which the report's last formation sample could catch (0.30 m of formation error in a launch of exp1)."""
    f = Fleet(ids=[1])
    f.run(0.2)
    states = []
    f.hub.taps.append(lambda key, data: key.endswith("/1/state") and states.append(data))
    f.cmd("start", start_t=f.clock.now() + 0.1)
    f.run_until(lambda: f.agents[1].phase == "FORMATION", 1.0)
    f.run(9.0)  # the centre's waypoints ([t, x, y, z]): at (1, 0, 0) from 8 s
    v = wire.StateValidator()
    before = v.decode(1, states[-1])
    assert before.p == pytest.approx((1.0, 0.0, 0.0), abs=1e-6)
    f.cmd("land")
    f.run(0.5)
    after = v.decode(1, states[-1])
    assert after.phase == "LANDED"
    assert after.p == pytest.approx(before.p, abs=0.05) and after.vel == (0.0, 0.0, 0.0)


def test_late_agent_joins_the_fleet_in_formation():
    f = Fleet(ids=[1, 2])
    f.fly_to_formation(settle_s=2.0)
    a3 = f.add(3)  # started late: it asks the fleet for its last command
    f.run_until(lambda: a3.phase == "TAKEOFF", 1.0)
    assert a3.last_cmd.cmd == "start" and a3.start_t == f.agents[2].start_t
    f.run_until(lambda: a3.phase == "FORMATION", 12.0)
    assert f.agents[3].formation_time(f.clock.now()) == pytest.approx(f.agents[2].formation_time(f.clock.now()))
    f.run(8.0)
    assert f.tracking_error(3) < 0.1


def test_late_joiner_acks_the_live_copy_of_a_command_its_query_adopted_first():
    """On a lossy link the query's reply can overtake the broadcast: the late agent adopts the command from the
    reply, then the live copy arrives; the operator waits for an ack of the live command, so it must get one."""
    f = Fleet(ids=[1, 2])
    f.run(0.5)
    c = f.cmd("takeoff")  # agents 1 and 2 hear it live; agent 3 is not up yet
    f.run(0.2)
    a3 = f.add(3)
    f.run_until(lambda: a3.phase == "TAKEOFF", 1.0)  # adopted from the fleet's last-command replies
    assert a3.last_cmd.cid == c.cid and a3.ack is None  # a late adoption is not an ack of anything
    f.buses[3]._cmds.append(wire.encode_command(c))  # the broadcast, overtaken on the way, arrives now
    f.step()
    assert a3.ack == c.cid and a3.ack_result == "ok" and a3.phase == "TAKEOFF"
    f.buses[3]._cmds.append(wire.encode_command(c))  # a resend of the same command changes nothing
    f.step()
    assert a3.ack == c.cid and a3.phase == "TAKEOFF"


def test_real_leader_eq14_and_orbiting_followers():
    """exp2: a leader vehicle flying the shuttle with eq. 14, followers orbiting it (time-varying slots)."""
    sc = load_scenario(Path(__file__).parent.parent / "scenarios" / "exp2-orbit.toml", ["fleet=exp2lockstep"])
    f = Fleet(scenario=sc)
    f.fly_to_formation(settle_s=15.0)
    assert f.agents[1].role == "leader" and f.px[1].mode == "OFFBOARD"
    assert f.tracking_error(1) < 0.05  # the fake PX4 has no disturbance: eq. 14 tracks the shuttle
    for vid in (2, 3, 4):
        assert f.tracking_error(vid) < 0.1, (vid, f.tracking_error(vid))
    assert {v: f.agents[v].nb.counts(f.clock.now())["ok"] for v in (2, 3, 4)} == {2: 2, 3: 1, 4: 1}
