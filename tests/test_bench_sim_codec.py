"""The simulator's telemetry fast path (sim.link.Link.send_payload, added for speed: docs/PERFORMANCE.md) sends
exactly the bytes pymavlink's pack would: same frames, same sequence numbers."""

from __future__ import annotations

import random

from pymavlink.dialects.v20 import common as mavlink

from sim.link import Link


class _Sink:
    def __init__(self):
        self.out = []

    def send(self, data):
        self.out.append(bytes(data))

    def recv(self):
        return []


def test_fast_frames_equal_pymavlink():
    rng = random.Random(6)
    fast, ref = Link(_Sink(), 7), Link(_Sink(), 7)
    assert fast.fast
    lpn, aq = mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_attitude_quaternion_message
    for k in range(600):
        vals = [rng.choice([0.0, rng.uniform(-50, 50)]) for _ in range(7)]
        t = rng.choice([0, k, 2**32 - 1 - k])
        if k % 2:
            fast.send_payload(lpn.id, lpn.crc_extra, lpn.unpacker.pack(t, *vals[:6]))
            ref.send(ref.mav.local_position_ned_encode(t, *vals[:6]))
        else:
            fast.send_payload(aq.id, aq.crc_extra, aq.unpacker.pack(t, *vals, 0.0, 0.0, 0.0, 0.0))
            ref.send(ref.mav.attitude_quaternion_encode(t, *vals))
    assert fast.transport.out == ref.transport.out
    assert fast.mav.seq == ref.mav.seq and fast.sent == ref.sent == 600
    # And pymavlink parses them back.
    parser = mavlink.MAVLink(None)
    msgs = [m for b in fast.transport.out for m in parser.parse_buffer(b) or []]
    assert len(msgs) == 600 and all(m.get_type() != "BAD_DATA" for m in msgs)


def _frames_both_ways(ap) -> tuple[list[bytes], list[bytes]]:
    """Every stream of `ap` at this instant: framed by Telemetry.tick's payload path, and by pymavlink from
    the builders' message objects, each on a fresh link with the same sequence numbers."""
    fast, ref = Link(_Sink(), ap.cfg.vehicle_id), Link(_Sink(), ap.cfg.vehicle_id)
    fast.interval_s = {mid: 1e-3 for mid in ap.telemetry.streams}
    links, ap.links = ap.links, [fast]
    try:
        ap.telemetry.tick(ap.t_s)
    finally:
        ap.links = links
    for mid in fast.interval_s:
        ref.send(ap.telemetry.builders[mid](ref.mav))
    return fast.transport.out, ref.transport.out


def test_every_stream_payload_equals_pymavlink_through_a_flight():
    from sim.config import Model, SimConfig
    from sim.testing import Harness, level_q

    h = Harness(SimConfig(vehicle_id=3, origin_enu_m=(1.5, -2.0, 0.0)))
    rng = random.Random(3)
    checked = 0
    for phase in range(4):
        if phase == 1:
            h.arm_and_takeoff(2.0)
        elif phase == 2:
            h.client.attitude(level_q(0.4), Model().hover_thrust)
            h.client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        elif phase == 3:
            h.client.command(mavlink.MAV_CMD_NAV_LAND)
        for _ in range(10):
            h.run(rng.uniform(0.05, 0.4), 0.01,
                  lambda hh: hh.client.attitude(level_q(rng.uniform(-1, 1)), Model().hover_thrust * 1.02))
            got, want = _frames_both_ways(h.ap)
            assert len(got) == len(h.ap.telemetry.streams)
            assert got == want
            checked += 1
    assert checked == 40
