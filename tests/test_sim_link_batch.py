"""The simulator sends what one advance() produced as one datagram per link, as PX4 does on a network link."""

from __future__ import annotations

import pytest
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


@pytest.mark.parametrize("t0_s", [1000.0, 1.8e9])  # a test clock; a real run's, Unix time (float steps of 0.24 us)
def test_streams_of_one_rate_share_datagrams_however_their_requests_arrive(t0_s):
    """The agent asks for ATTITUDE_QUATERNION and LOCAL_POSITION_NED at its control rate in two commands, and
    retries one until it is acknowledged. Each request restarts its stream; on the physics-clock grid both
    still fall due in the same outer tick, so a period costs the agent one datagram to read, not two."""
    h = Harness(SimConfig(vehicle_id=2), t0_s=t0_s)
    link = h.ap.links[0]
    interval_us = 1e6 / 50.0
    h.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, interval_us)
    h.run(0.03)  # the second request lands three outer ticks later, and a retry of it later still
    h.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us)
    h.run(0.06)  # (each 10 ms off the 20 ms period of the first)
    h.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us)
    h.run(0.05)
    tap = link.transport = Tap(link.transport)
    h.run(2.0)  # 200 outer ticks of 10 ms
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    by_datagram = [parser.parse_buffer(d) or [] for d in tap.datagrams]
    kinds = [{m.get_type() for m in msgs} for msgs in by_datagram]
    assert len(kinds) >= 100  # 2 s of 50 Hz
    assert all({"ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"} <= k for k in kinds)  # always together, and the 10 Hz
    # and slower streams ride in the same datagrams: one datagram per period, no more
    boot_ms = [m.time_boot_ms for msgs in by_datagram for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"]
    assert {b - a for a, b in zip(boot_ms, boot_ms[1:], strict=False)} == {20}  # no burst, no gap
