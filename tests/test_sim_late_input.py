"""The real-time simulator wakes when its telemetry is due, not at every outer tick, and still acts on each
datagram at the outer tick that would have read it had it woken for every tick (sim/autopilot.py `next_wake_s`,
`_handle_input`; the arrival stamps of sim/transport.py)."""

from __future__ import annotations

import math
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import SimAutopilot
from sim.clock import ManualClock, ScaledWallClock
from sim.config import SimConfig
from sim.ports import free_udp_port
from sim.testing import Client
from sim.transport import UdpTransport

T0_S = 1.8e9  # a real run's physics origin is Unix time (floats 0.24 us apart)
DT_S = 0.001
HOVER = 0.5
WAKE_LATE_S = 5e-5  # a real loop wakes a little after the time it asked for (and a float t0 + k dt may round below)


class WallClock(ManualClock):
    """A manual clock whose run time is wall time (speed 1), as the real-time process's clock maps them."""

    def wall_at(self, t_s: float) -> float:
        return t_s


class StampedPipe:
    """The simulator's end of a datagram pipe: each datagram delivered carries the time it arrived, as the kernel
    stamps them for UdpTransport; with `stamps` False, as a transport that cannot tell."""

    def __init__(self, clock: ManualClock, stamps: bool):
        self.clock, self.stamps_arrivals = clock, stamps
        self.inbox: list[tuple[float, bytes]] = []
        self.sent: list[bytes] = []

    def deliver(self, data: bytes) -> None:
        self.inbox.append((self.clock.now(), bytes(data)))

    def send(self, data: bytes) -> None:
        self.sent.append(bytes(data))

    def recv(self) -> list[bytes]:
        return [d for _, d in self.recv_timed()]

    def recv_timed(self):
        out = [(t if self.stamps_arrivals else None, d) for t, d in self.inbox]
        self.inbox.clear()
        return out


class ToSim:
    def __init__(self, pipe: StampedPipe):
        self.pipe = pipe

    def send(self, data: bytes) -> None:
        self.pipe.deliver(data)

    def recv(self) -> list[bytes]:
        return []


def fly(stamps: bool, seconds: float = 3.0, phase_s: float = 0.0037):
    """An offboard flight on a 50 Hz attitude stream whose datagrams arrive off the ticks (phase_s after each
    20 ms), with a mode change and an arm command in between. Events run in time order: the client's sends, and
    the simulator's advances at the times its real-time loop would wake (`next_wake_s`). Returns the autopilot,
    the wake times and what the simulator handled when (its setpoint times)."""
    clock = WallClock(T0_S)
    pipe = StampedPipe(clock, stamps)
    ap = SimAutopilot(SimConfig(vehicle_id=1), pipe, clock, t0_s=T0_S)
    client = Client(ToSim(pipe), 1)
    sends = []
    for k in range(int(seconds * 50)):
        t = T0_S + phase_s + 0.02 * k
        tilt = 0.05 * math.sin(0.3 * k)
        q = (math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0)
        sends.append((t, lambda q=q, k=k: client.attitude(q, HOVER + 0.05 * math.sin(0.2 * k))))
    sends.append((T0_S + 0.5053, lambda: client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)))
    sends.append((T0_S + 0.6111, lambda: client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)))
    sends.sort(key=lambda e: e[0], reverse=True)

    def advance_to(t: float) -> None:  # the client's sends up to t, each at its time, then the simulator's wake
        while sends and sends[-1][0] <= t:
            t_send, send = sends.pop()
            clock.set(t_send)
            send()
        clock.set(t)
        ap.advance(t)

    wakes, t_setpoints = [], []
    end = T0_S + seconds - 0.01
    while (wake := ap.next_wake_s() + WAKE_LATE_S) <= end:
        advance_to(wake)
        wakes.append(wake)
        if not t_setpoints or ap.commander.t_setpoint != t_setpoints[-1]:
            t_setpoints.append(ap.commander.t_setpoint)
    advance_to(end + 0.01 + WAKE_LATE_S)  # both ways to one instant: one physics step after the outer tick at `end`
    return ap, wakes, t_setpoints


def test_late_reads_fly_the_same_flight_as_waking_at_every_outer_tick_with_half_the_wake_ups():
    every_tick, wakes_1, _ = fly(stamps=False)
    late, wakes_2, _ = fly(stamps=True)
    assert every_tick.mode_name == late.mode_name == "Offboard" and late.commander.armed
    assert late.truth.position_m[2] > 0.2  # it flew: the thrust stream lifted it
    # The same physics, bit for bit: every setpoint and command acted at the same outer tick either way.
    assert late.plant.snapshot() == every_tick.plant.snapshot()
    assert late.step_index == every_tick.step_index
    # Every outer tick (100 Hz) against every telemetry tick (the 50 Hz control-rate streams), over 2.98 s.
    assert len(wakes_1) == 299 and len(wakes_2) == 150
    assert {round((b - a) * 1e3, 3) for a, b in zip(wakes_2, wakes_2[1:], strict=False)} == {20.0}


@pytest.mark.parametrize(("phase_s", "first_ticks_ms"), [(0.0037, [10.0, 30.0, 50.0]), (0.0137, [20.0, 40.0, 60.0])])
def test_a_datagram_read_late_acts_at_the_outer_tick_after_its_arrival(phase_s, first_ticks_ms):
    """The loop wakes 1 ms after every second 10 ms tick and reads then what arrived in the last 20 ms. A setpoint
    is still handled (commander.t_setpoint: the physics time it was taken at) at the first tick whose wake-up, had
    the loop woken for every tick, would have read it: 3.7 ms after a 20 ms tick, at the tick between two wakes
    (not at the later one of the wake); 13.7 ms after, at the tick of the wake (not at the earlier one, before it
    arrived, as a read of everything at the first tick of the catch-up would)."""
    ap, wakes, t_setpoints = fly(stamps=True, seconds=1.0, phase_s=phase_s)
    ticks_ms = [round((t - T0_S) * 1e3, 3) for t in t_setpoints[1:]]
    assert ticks_ms[:3] == first_ticks_ms
    assert {round(t - first_ticks_ms[0]) % 20 for t in ticks_ms} == {0}
    assert all(round(round((w - T0_S) * 1e3, 2) % 20, 2) == 1.05 for w in wakes)  # a step after each 20 ms


def test_a_reply_waits_at_most_the_wake_gap():
    """The price of the late read: a COMMAND_ACK leaves at the next wake, at most MAX_WAKE_GAP_S (20 ms) after
    the command arrived, where a wake at every tick sent it within 10 ms."""
    from sim.autopilot import MAX_WAKE_GAP_S

    clock = WallClock(T0_S)
    pipe = StampedPipe(clock, stamps=True)
    ap = SimAutopilot(SimConfig(vehicle_id=1), pipe, clock, t0_s=T0_S)
    client = Client(ToSim(pipe), 1)
    lags = []
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for k in range(40):
        t_cmd = clock.now() + 0.0003 + 0.0029 * (k % 7)  # phases all round the 20 ms between wakes
        while ap.next_wake_s() + WAKE_LATE_S <= t_cmd:
            clock.set(ap.next_wake_s() + WAKE_LATE_S)
            ap.advance(clock.now())
        clock.set(t_cmd)
        client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        pipe.sent.clear()
        while not any(m.get_type() == "COMMAND_ACK" for d in pipe.sent for m in parser.parse_buffer(d) or []):
            clock.set(ap.next_wake_s() + WAKE_LATE_S)
            ap.advance(clock.now())
        lags.append(clock.now() - t_cmd)
    assert max(lags) <= MAX_WAKE_GAP_S + DT_S + WAKE_LATE_S + 1e-6
    assert max(lags) > 0.0105  # some wait longer than waking at every tick would make them


def test_with_every_stream_off_the_loop_still_wakes_every_gap_and_with_a_fast_stream_at_every_tick():
    from sim.autopilot import MAX_WAKE_GAP_S

    clock = WallClock(T0_S)
    ap = SimAutopilot(SimConfig(vehicle_id=1), StampedPipe(clock, stamps=True), clock, t0_s=T0_S)

    def gaps_ms(n: int) -> set[float]:
        wakes = []
        for _ in range(n):
            wakes.append(ap.next_wake_s())
            clock.set(wakes[-1] + WAKE_LATE_S)
            ap.advance(clock.now())
        return {round((b - a) * 1e3, 3) for a, b in zip(wakes, wakes[1:], strict=False)}

    gaps_ms(3)
    link = ap.links[0]
    for mid in list(link.interval_s):
        link.set_interval(mid, -1)
    assert gaps_ms(10) <= {round(MAX_WAKE_GAP_S * 1e3, 3), 10.0} and round(MAX_WAKE_GAP_S * 1e3, 3) in gaps_ms(10)
    link.set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 1e4)  # 100 Hz: due at every outer tick
    gaps_ms(2)
    assert gaps_ms(10) == {10.0}


def test_the_udp_transport_stamps_each_datagram_with_its_arrival():
    port = free_udp_port()
    t = UdpTransport(("127.0.0.1", port), ("127.0.0.1", free_udp_port()))
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert t.stamps_arrivals
        # Linux turns its receive stamps on a moment after the first socket asks (a deferred static key); until
        # then a datagram gets the time of its read. A simulator's socket is hours old by the time it matters.
        time.sleep(0.2)
        before = time.time()
        sender.sendto(b"one", ("127.0.0.1", port))
        time.sleep(0.05)  # the datagram waits in the socket: its stamp is its arrival, not this read
        sender.sendto(b"two", ("127.0.0.1", port))
        deadline = time.monotonic() + 2.0
        got = []
        while len(got) < 2 and time.monotonic() < deadline:
            got += t.recv_timed()
        read_at = time.time()
        assert [d for _, d in got] == [b"one", b"two"]
        (t1, _), (t2, _) = got
        assert before - 0.001 <= t1 < t2 <= read_at
        assert t2 - t1 >= 0.045  # the stamps are the arrivals, 50 ms apart, not the read of both at once
    finally:
        sender.close()
        t.close()


def test_the_process_clock_maps_run_time_to_the_wall():
    c = ScaledWallClock(speed=2.0, epoch_s=1000.0)
    assert c.wall_at(1010.0) == 1005.0  # at speed 2, 10 run seconds after the epoch are 5 wall seconds
    now = time.time()
    assert abs(c.wall_at(c.now()) - now) < 0.05
