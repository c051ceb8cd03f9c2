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
