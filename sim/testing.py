"""Helpers to drive a SimAutopilot in process: a minimal MAVLink client and a lockstep harness.

Used by the simulator's tests and handy for the launcher's lockstep mode: `Harness` owns the autopilot,
a ManualClock and the client end of an in-memory pipe, and steps time explicitly.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import SimAutopilot
from sim.clock import ManualClock
from sim.config import SimConfig
from sim.transport import MemoryTransport

GRAVITY_M_S2 = 9.80665
ACCEL_ONLY_YAW = 0x83F  # acceleration only, yaw used
ACCEL_ONLY = 0xC3F  # acceleration only, yaw ignored (MAVSDK's)


class Client:
    """The offboard computer's side of a link: packs commands and setpoints, keeps what arrives."""

    def __init__(self, transport, target_system: int, system_id: int = 245, component_id: int = 191):
        self.transport = transport
        self.target = target_system
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.received: list = []

    def send(self, msg) -> None:
        self.transport.send(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) & 0xFF

    def poll(self) -> list:
        new = []
        for data in self.transport.recv():
            new.extend(m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
        self.received.extend(new)
        return new

    def of_type(self, name: str) -> list:
        return [m for m in self.received if m.get_type() == name]

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(self.target, 1, command, 0, *p))

    def attitude(self, q, thrust: float, type_mask: int = 0x07) -> None:
        self.send(self.mav.set_attitude_target_encode(0, self.target, 1, type_mask, q, 0.0, 0.0, 0.0, thrust))

    def accel(self, an: float, ae: float, ad: float, yaw: float = 0.0, type_mask: int = ACCEL_ONLY_YAW,
              frame: int = mavlink.MAV_FRAME_LOCAL_NED) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            0, self.target, 1, frame, type_mask, 0, 0, 0, 0, 0, 0, an, ae, ad, yaw, 0))

    def position(self, n: float, e: float, d: float, yaw: float = 0.0) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            0, self.target, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x9F8, n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0))


class Harness:
    """SimAutopilot + ManualClock + Client over a MemoryTransport, stepped in lockstep."""

    def __init__(self, config: SimConfig, t0_s: float = 1000.0):
        self.clock = ManualClock(t0_s)
        sim_end, client_end = MemoryTransport.pair()
        self.ap = SimAutopilot(config, sim_end, self.clock)
        self.client = Client(client_end, config.vehicle_id)

    @property
    def t(self) -> float:
        return self.clock.now()

    def run(self, duration_s: float, step_s: float = 0.01, each=None) -> None:
        """Advance time; `each(harness)` runs every step (an outer loop sending setpoints)."""
        end = self.clock.now() + duration_s
        while self.clock.now() < end - 1e-9:
            if each is not None:
                each(self)
            self.clock.advance(step_s)
            self.ap.advance(self.clock.now())
            self.client.poll()

    def ack(self, command: int) -> int | None:
        """Result of the most recent COMMAND_ACK for `command` (None if none arrived)."""
        acks = [m for m in self.client.of_type("COMMAND_ACK") if m.command == command]
        return acks[-1].result if acks else None

    def arm_and_takeoff(self, settle_s: float = 4.0) -> None:
        self.client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
        self.run(settle_s)


def level_q(yaw_ned_rad: float = 0.0):
    return (math.cos(yaw_ned_rad / 2), 0.0, 0.0, math.sin(yaw_ned_rad / 2))


