"""The simulator sends what one advance() produced as one datagram per link, as PX4 does on a network link."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from sim.config import SimConfig
from sim.link import BATCH_BYTES
from sim.testing import Harness


class Tap:
    """Wraps the sim's transport end: records every datagram it sends."""

    def __init__(self, inner):
        self.inner = inner
        self.datagrams: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.datagrams.append(bytes(data))
        self.inner.send(data)

    def recv(self):
        return self.inner.recv()


def test_one_datagram_per_advance_holds_every_frame_and_pymavlink_reads_them_all():
    h = Harness(SimConfig(vehicle_id=2))
    link = h.ap.links[0]
    tap = link.transport = Tap(link.transport)
    h.arm_and_takeoff(settle_s=3.0)  # 300 advances of 10 ms: telemetry, acks, parameter and mode replies
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    frames_per_datagram = []
    for d in tap.datagrams:
        msgs = parser.parse_buffer(d) or []
        assert all(m.get_type() != "BAD_DATA" for m in msgs)
        frames_per_datagram.append(len(msgs))
    assert len(tap.datagrams) <= 301  # at most one per advance() (the control-rate streams alone are 2 per tick)
    assert sum(frames_per_datagram) == link.sent  # nothing lost or split
    assert max(frames_per_datagram) >= 3 and max(len(d) for d in tap.datagrams) <= BATCH_BYTES
    assert h.ack(mavlink.MAV_CMD_NAV_TAKEOFF) == mavlink.MAV_RESULT_ACCEPTED  # the client read them as before
    assert h.ap.truth.position_m[2] > 0.5


def test_unbatched_link_sends_one_frame_per_datagram():
    h = Harness(SimConfig(vehicle_id=2))
    link = h.ap.links[0]
    link.batch = False
    tap = link.transport = Tap(link.transport)
    h.run(1.0)
    assert len(tap.datagrams) == link.sent > 50
