"""The agent's MAVLink fast path (agent.mavlink_codec) against pymavlink: same bytes out, same state in."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from agent import mavlink_codec as codec
from agent.clock import ManualClock
from agent.mavlink_link import MavlinkLink

pytestmark = pytest.mark.skipif(not codec.FAST, reason="pymavlink without its C CRC: no fast path to test")


class Sink:
    def __init__(self):
        self.sent: list[bytes] = []
        self.inbox: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sent.append(bytes(data))

    def recv(self) -> list[bytes]:
        out, self.inbox = self.inbox, []
        return out


class SlowLink(MavlinkLink):
    """The pymavlink-only path: what the link did before the codec existed."""

    fast = False  # type: ignore[assignment]


unit = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@settings(max_examples=300, deadline=None)
@given(q=st.tuples(unit, unit, unit, unit), thrust=st.floats(0.0, 1.0, width=32),
       t=st.floats(10.0, 5000.0), seq=st.integers(0, 255), tsys=st.integers(0, 255))
def test_attitude_setpoint_bytes_equal_pymavlink(q, thrust, t, seq, tsys):
    n = math.sqrt(sum(x * x for x in q))
    if n < 0.5:
        q = (1.0, 0.0, 0.0, 0.0)
    else:
        q = tuple(x / n for x in q)
    out = []
    for cls in (MavlinkLink, SlowLink):
        link = cls(Sink(), ManualClock(10.0), sysid=3)
        link.mav.seq, link.target_system, link.target_component = seq, tsys, 1
        assert link.send_attitude(q, thrust, t)
        out.append(link.transport.sent[-1])
        assert link.mav.seq == (seq + 1) & 0xFF
    assert out[0] == out[1]


@settings(max_examples=300, deadline=None)
@given(a=st.tuples(st.floats(-50, 50, width=32), st.floats(-50, 50, width=32), st.floats(-50, 50, width=32)),
       t=st.floats(10.0, 5000.0), seq=st.integers(0, 255))
def test_accel_setpoint_bytes_equal_pymavlink(a, t, seq):
    out = []
    for cls in (MavlinkLink, SlowLink):
        link = cls(Sink(), ManualClock(10.0), sysid=3)
        link.mav.seq = seq
        assert link.send_accel(a, t)
        out.append(link.transport.sent[-1])
    assert out[0] == out[1]


def _telemetry(rng: random.Random, sender: mav.MAVLink) -> bytes:
    kind = rng.random()
    if kind < 0.4:
        m = mav.MAVLink_local_position_ned_message(rng.randrange(2**32), *(rng.uniform(-100, 100) for _ in range(6)))
    elif kind < 0.8:
        q = [rng.uniform(-1, 1) for _ in range(4)]
        if rng.random() < 0.1:
            q = [0.0, 0.0, 0.0, 0.0]  # all-zero tail: the sender strips it, the reader must pad it back
        m = mav.MAVLink_attitude_quaternion_message(rng.randrange(2**32), *q, *(rng.uniform(-3, 3) for _ in range(3)),
                                                    [0.0] * 4)
    elif kind < 0.84:
        m = mav.MAVLink_global_position_int_message(rng.randrange(2**32), 473_900_000 + rng.randrange(-9999, 9999),
                                                    85_400_000 + rng.randrange(-9999, 9999),
                                                    rng.randrange(-10_000, 100_000), rng.randrange(0, 100_000),
                                                    *(rng.randrange(-2000, 2000) for _ in range(3)), 0)
    elif kind < 0.87:
        m = mav.MAVLink_attitude_message(rng.randrange(2**32), *(rng.uniform(-3, 3) for _ in range(6)))
    elif kind < 0.89:
        m = mav.MAVLink_sys_status_message(*(rng.randrange(2**16) for _ in range(3)), 500, 12000, -1, 0, 0, 0, 0, 0,
                                           0, 90, 0, 0, 0)
    elif kind < 0.9:
        m = mav.MAVLink_home_position_message(473977418, 85455939, 488000, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, 0)
    elif kind < 0.93:
        m = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 129, rng.randrange(2**24),
                                          mav.MAV_STATE_ACTIVE, 3)
    else:
        m = mav.MAVLink_extended_sys_state_message(0, rng.choice((1, 2)))
    data = m.pack(sender)
    sender.seq = (sender.seq + 1) & 0xFF
    return data


def _state(link: MavlinkLink) -> tuple:
    return (link.p_world, link.v_world, link.t_pos, link.q_world, link.t_att, link.armed, link.main_mode,
            link.landed_state, link.rx_messages, link.rx_errors, link.autopilot_seen, link.target_system,
            link.target_component, link.sub_mode, link.last_hb_t)


@pytest.mark.parametrize("seed,source", [(0, "local"), (1, "local"), (2, "global"), (3, "global")])
def test_telemetry_fast_path_gives_the_state_pymavlink_gives(seed, source):
    """Random datagrams (1-3 frames each, mixed hot and other messages, some corrupted, some from another system)
    leave a fast and a pymavlink-only link in the same state after every datagram."""
    rng = random.Random(seed)
    ours = mav.MAVLink(None, srcSystem=3, srcComponent=1)
    other = mav.MAVLink(None, srcSystem=9, srcComponent=1)
    kw = {"origin": (1.0, -2.0, 0.5), "position_source": source, "geodetic_origin": (47.39, 8.54, 488.0)}
    links = [MavlinkLink(Sink(), ManualClock(10.0), sysid=3, **kw), SlowLink(Sink(), ManualClock(10.0), sysid=3, **kw)]
    fast_frames = 0
    for i in range(600):
        frames = [_telemetry(rng, other if rng.random() < 0.05 else ours) for _ in range(rng.choice((1, 1, 2, 3)))]
        data = b"".join(frames)
        r = rng.random()
        if r < 0.05:  # a flipped bit somewhere
            b = bytearray(data)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            data = bytes(b)
        elif r < 0.07:
            data = data[:-3]  # truncated
        fast_frames += len(codec.split(data)[0])
        for link in links:
            link.transport.inbox.append(data)
            link.poll(10.0 + 0.01 * i)
        assert _state(links[0]) == _state(links[1]), i
    assert fast_frames > 500  # the fast path did run
    assert links[0].rx_errors > 0 and links[0].p_world is not None and links[0].q_world is not None


def test_signed_or_unknown_frames_are_left_to_pymavlink():
    sender = mav.MAVLink(None, srcSystem=3, srcComponent=1)
    lpn = mav.MAVLink_local_position_ned_message(1, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0).pack(sender)
    signed = bytearray(lpn)
    signed[2] = 1  # incompat flag: signed
    assert codec.split(bytes(signed)) == ([], 0)
    ack = mav.MAVLink_command_ack_message(400, 0).pack(sender)  # not on the fast path: pymavlink's
    frames, off = codec.split(lpn + ack + lpn)
    assert off == len(lpn) and frames[0][0] == 32 and frames[0][3][1:4] == (1.0, 2.0, 3.0)
    # The 1 Hz HEARTBEAT that leads a datagram is read here too, with its source component.
    hb = mav.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3).pack(sender)
    frames, off = codec.split(hb + lpn)
    assert off == len(hb + lpn) and frames[0][:3] == (0, 3, 1) and frames[0][3][:4] == (0, 2, 12, 129)
