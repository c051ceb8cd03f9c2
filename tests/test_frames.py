"""Frames: WGS-84 -> ENU tangent plane against known values; GLOBAL_POSITION_INT in the link; scenario keys;
and fleets whose autopilots' local frames all differ (different EKF origins) flying the right formation, with
local positions + origins, with a shared geodetic origin, and with a mix of both (lockstep, real MAVLink
bytes between each agent and its simulator)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mav

from agent.clock import ManualClock
from agent.frames import (
    TangentPlane,
    geodetic_to_ecef,
    geodetic_to_enu,
    global_position_int_to_world,
)
from agent.mavlink_link import MavlinkLink
from agent.scenario import ScenarioError, load_scenario

HOME = (47.397742, 8.545594, 488.0)  # formation-sim's default home (PX4 SITL's Zurich)


# ------------------------------------------------------------------------------------------ pure functions


def test_ecef_known_points():
    assert geodetic_to_ecef(0.0, 0.0, 0.0) == pytest.approx((6378137.0, 0.0, 0.0))
    x, y, z = geodetic_to_ecef(90.0, 0.0, 0.0)
    assert abs(x) < 1e-6 and abs(y) < 1e-6 and z == pytest.approx(6356752.314245, abs=1e-6)  # WGS-84 b
    assert geodetic_to_ecef(0.0, 90.0, 100.0) == pytest.approx((0.0, 6378237.0, 0.0), abs=1e-6)


def test_enu_matches_matlab_geodetic2enu_example():
    # MATLAB Mapping Toolbox geodetic2enu documentation: Matterhorn seen from Zermatt (WGS-84):
    # xEast = -7134.8, yNorth = -4556.3, zUp = 2852.4 m
    e, n, u = geodetic_to_enu(45.976, 7.658, 4531.0, (46.017, 7.750, 1673.0))
    assert (e, n, u) == pytest.approx((-7134.8, -4556.3, 2852.4), abs=0.06)


def test_enu_small_offsets_and_radii_of_curvature():
    lat0, lon0, h0 = HOME
    a, e2 = 6378137.0, 6.69437999014e-3
    s2 = math.sin(math.radians(lat0)) ** 2
    m = a * (1 - e2) / (1 - e2 * s2) ** 1.5  # meridian radius of curvature
    nn = a / math.sqrt(1 - e2 * s2)  # prime vertical radius
    d = 1e-5  # degrees: ~1.1 m north, ~0.75 m east
    east = geodetic_to_enu(lat0, lon0 + d, h0, HOME)
    north = geodetic_to_enu(lat0 + d, lon0, h0, HOME)
    up = geodetic_to_enu(lat0, lon0, h0 + 2.5, HOME)
    assert east == pytest.approx(((nn + h0) * math.cos(math.radians(lat0)) * math.radians(d), 0.0, 0.0), abs=1e-6)
    assert north == pytest.approx((0.0, (m + h0) * math.radians(d), 0.0), abs=1e-6)
    assert up == pytest.approx((0.0, 0.0, 2.5), abs=1e-9)
    assert geodetic_to_enu(*HOME, HOME) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    plane = TangentPlane(HOME)
    for p in [(47.3978, 8.5457, 490.0), (47.39, 8.54, 480.0), (-33.9, 151.2, 10.0)]:
        assert plane.enu(*p) == pytest.approx(geodetic_to_enu(*p, HOME), abs=1e-6)


def test_global_position_int_fields():
    plane = TangentPlane(HOME)
    lat, lon = round(HOME[0] * 1e7), round(HOME[1] * 1e7)
    p, v = global_position_int_to_world(plane, lat + 90, lon, round((HOME[2] + 1.0) * 1000), 120, -30, -50)
    assert p[0] == pytest.approx(0.0, abs=0.01) and p[1] == pytest.approx(1.0, abs=0.01)
    assert p[2] == pytest.approx(1.0, abs=1e-3)
    assert v == pytest.approx((-0.3, 1.2, 0.5))  # ENU from NED cm/s


# ------------------------------------------------------------------------------------------ the link


class _Pipe:
    def __init__(self):
        self.out = []
        self.inbox = []

    def send(self, data):
        self.out.append(data)

    def recv(self):
        x, self.inbox = self.inbox, []
        return x


def _feed(link, pipe, msgs, now):
    px4 = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    pipe.inbox = [m.pack(px4) for m in msgs]
    link.poll(now)


def test_link_global_source_ignores_the_local_origin():
    pipe = _Pipe()
    clock = ManualClock(10.0)
    link = MavlinkLink(pipe, clock, sysid=2, origin=(50.0, 50.0, 0.0), position_source="global",
                       geodetic_origin=HOME)
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, 0, 3, 3)
    lat, lon = round(HOME[0] * 1e7), round(HOME[1] * 1e7)
    _feed(link, pipe, [hb, mav.MAVLink_local_position_ned_message(0, 5.0, 5.0, -1.0, 0, 0, 0),
                       mav.MAVLink_global_position_int_message(0, lat + 180, lon, round(HOME[2] * 1000) + 1500,
                                                               1500, 0, 0, 0, 0)], 10.0)
    assert link.p_world == pytest.approx((0.0, 2.0, 1.5), abs=0.02)  # the LOCAL message was not used
    assert link.v_world == pytest.approx((0.0, 0.0, 0.0))
    asked = {m.param1 for m in (mav.MAVLink(None).parse_buffer(b"".join(pipe.out)) or [])
             if m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in asked
    with pytest.raises(ValueError, match="geodetic origin"):
        MavlinkLink(pipe, clock, sysid=2, position_source="global")


def test_link_local_source_unchanged():
    pipe = _Pipe()
    link = MavlinkLink(pipe, ManualClock(1.0), sysid=2, origin=(1.0, 2.0, 0.5))
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, 0, 3, 3)
    _feed(link, pipe, [hb, mav.MAVLink_local_position_ned_message(0, 3.0, 4.0, -1.0, 0.1, 0.2, -0.3),
                       mav.MAVLink_global_position_int_message(0, 1, 1, 0, 0, 0, 0, 0, 0)], 1.0)
    assert link.p_world == pytest.approx((5.0, 5.0, 1.5)) and link.v_world == pytest.approx((0.2, 0.1, 0.3))


# ------------------------------------------------------------------------------------------ scenario keys

BASE = """
name = "frames"
fleet = "frames"
duration = 20.0
{frames}
[control]
k = 1.4
gamma = 1.2
zeta = 0.0
[formation]
centre = {{ type = "static", position = [0, 0, 1] }}
[[vehicles]]
id = 1
role = "leader"
start = [0.0, 0.0, 0.0]
origin = [0.0, 0.0, 0.0]
{v1}
[[vehicles]]
id = 2
slot = [1.0, 0.0, 0.0]
start = [1.6, -0.5, 0.0]
origin = [1.6, -0.5, 0.0]
{v2}
[[vehicles]]
id = 3
slot = [0.0, 1.0, 0.0]
start = [-0.4, 1.5, 0.0]
origin = [-3.0, 7.0, 0.0]
{v3}
[[edges]]
from = 1
to = 2
[[edges]]
from = 2
to = 3
[[edges]]
from = 1
to = 3
"""


def _write(tmp_path, frames="", v1="", v2="", v3=""):
    path = tmp_path / "frames.toml"
    path.write_text(BASE.format(frames=frames, v1=v1, v2=v2, v3=v3))
    return path


def test_scenario_frames_keys(tmp_path):
    sc = load_scenario(_write(tmp_path))
    assert sc.frames.geodetic_origin is None and sc.position_source(2) == "local"
    sc = load_scenario(_write(tmp_path, '[frames]\ngeodetic_origin = [47.4, 8.5, 488.0]\nposition_source = "global"',
                              v3='position_source = "local"'))
    assert sc.frames.geodetic_origin == (47.4, 8.5, 488.0)
    assert [sc.position_source(i) for i in (1, 2, 3)] == ["global", "global", "local"]
    with pytest.raises(ScenarioError, match='frames.position_source: "global" needs frames.geodetic_origin'):
        load_scenario(_write(tmp_path, '[frames]\nposition_source = "global"'))
    with pytest.raises(ScenarioError, match=r"vehicles\[1\].position_source"):
        load_scenario(_write(tmp_path, v2='position_source = "global"'))
    with pytest.raises(ScenarioError, match="frames.geodetic_origin"):
        load_scenario(_write(tmp_path, "[frames]\ngeodetic_origin = [95.0, 8.5, 488.0]"))
    with pytest.raises(ScenarioError, match="frames.position_source: must be one of"):
        load_scenario(_write(tmp_path, '[frames]\nposition_source = "gps"'))
    with pytest.raises(ScenarioError, match="frames.datum: unknown key"):
        load_scenario(_write(tmp_path, '[frames]\ndatum = "wgs84"'))


# ------------------------------------------------------------------------------------------ flights


def _fly(path, seconds=14.0):
    """Lockstep: take off, start, fly; return (true world positions from the simulators, the agents' own)."""
    from launcher.inproc import InProcFleet
    from launcher.sequence import Sequencer

    sc = load_scenario(path)
    fleet = InProcFleet(sc, path)
    seq = Sequencer(sc, fleet, poll_s=0.1)
    seq.wait_until("ready", lambda s: all(s.get(i, {}).get("ready") for i in sc.ids), 30.0)
    seq.command("takeoff")
    seq.wait_until("READY", seq.all_in(sc.ids, "READY"), 40.0)
    seq.command("start", start_t=fleet.now() + 0.5)
    fleet.advance(seconds)
    truth = {}
    for sim, v in zip(fleet.sims, [v for v in sc.vehicles if v.role != "virtual"], strict=True):
        p = sim.plant
        truth[v.id] = (p.pe, p.pn, -p.pd)  # world NED -> ENU
    belief = {a.vid: a.link.p_world for a in fleet.agents}
    return sc, truth, belief, fleet


def _formation_error(sc, pos):
    err = 0.0
    slots = {v.id: v.slot for v in sc.vehicles}
    for e in sc.edges:
        d = [slots[e.child][k] - slots[e.parent][k] for k in range(3)]
        rel = [pos[e.child][k] - pos[e.parent][k] for k in range(3)]
        err = max(err, math.dist(rel, d))
    return err


@pytest.mark.parametrize("mode", ["local", "global", "mixed"])
def test_different_local_frames_fly_the_right_formation(tmp_path, mode):
    if mode == "local":
        path = _write(tmp_path)
    elif mode == "global":  # the EKF origins are irrelevant now: every position comes from GPS
        path = _write(tmp_path, f'[frames]\ngeodetic_origin = {list(HOME)}\nposition_source = "global"')
    else:
        path = _write(tmp_path, f"[frames]\ngeodetic_origin = {list(HOME)}", v2='position_source = "global"')
    sc, truth, belief, fleet = _fly(path)
    for i in sc.ids:  # each agent's world position is the true one: its frame was mapped right
        assert math.dist(truth[i], belief[i]) < 0.03, (i, truth[i], belief[i])
    assert fleet.statuses[3]["phase"] == "FORMATION"
    err = _formation_error(sc, truth)
    assert err < 0.1, (mode, err, truth)
    # and the whole formation sits where the scenario puts it (leader at the centre, 1 m up)
    assert math.dist(truth[1], (0.0, 0.0, 1.0)) < 0.1, truth[1]


def test_a_wrong_origin_really_shows(tmp_path):
    """Control: vehicle 3's autopilot frame is NOT where the scenario says (origin off by 1 m east); with
    local positions its formation is off by that metre, with the shared geodetic origin it is right."""
    path = _write(tmp_path, v3="model = { mass_kg = 1.35 }")
    text = path.read_text().replace("origin = [-3.0, 7.0, 0.0]", "origin = [-2.0, 7.0, 0.0]")
    path.write_text(text)
    sim_text = text  # the simulator uses its own copy: its true EKF origin stays at x = -3
    sim_path = tmp_path / "frames-sim.toml"
    sim_path.write_text(sim_text.replace("origin = [-2.0, 7.0, 0.0]", "origin = [-3.0, 7.0, 0.0]"))
    from launcher import inproc

    orig = inproc.load_sim_config
    inproc.load_sim_config = lambda _p, vid: orig(sim_path, vid)
    try:
        sc, truth, _, _ = _fly(path)
        off = _formation_error(sc, truth)
        path.write_text(text.replace("[control]", f'[frames]\ngeodetic_origin = {list(HOME)}\n'
                                                   f'position_source = "global"\n[control]'))
        sc, truth, _, _ = _fly(path)
        ok = _formation_error(sc, truth)
    finally:
        inproc.load_sim_config = orig
    assert off > 0.8 and ok < 0.1, (off, ok)
