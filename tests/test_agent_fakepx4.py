"""A minimal PX4 stand-in for the agent's tests (not the simulator): modes, acks, telemetry, a point mass.

It speaks the PX4 subset the agent uses over any transport (memory or UDP): HEARTBEAT with PX4 custom
modes, COMMAND_ACK, LOCAL_POSITION_NED, ATTITUDE_QUATERNION, EXTENDED_SYS_STATE, OFFBOARD only with a
recent setpoint stream, offboard-loss -> Hold after 1 s. Physics: a double integrator driven by the
acceleration setpoint (accel mode) or by thrust and attitude (attitude mode); AUTO modes move at 1 m/s.
Also imported by other test_agent_* files; its own tests check it against the agent's link.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mav

from agent.control.thrust import G
from agent.mavlink_link import enu_to_ned, q_enu_flu_to_ned_frd, q_ned_frd_to_enu_flu

MODES = {"OFFBOARD": (6, 0), "TAKEOFF": (4, 2), "LOITER": (4, 3), "LAND": (4, 6)}


class _W:
    def __init__(self, t):
        self.t = t

    def write(self, b):
        self.t.send(bytes(b))


class FakePX4:
    def __init__(self, transport, sysid: int = 1, start=(0.0, 0.0, 0.0), hover_thrust: float = 0.47,
                 takeoff_alt: float = 1.0, telemetry_hz: float = 50.0):
        self.tr = transport
        self.m = mav.MAVLink(_W(transport), srcSystem=sysid, srcComponent=1)
        self.m.robust_parsing = True
        self.p = list(start)  # world ENU
        self.v = [0.0, 0.0, 0.0]
        self.hover = hover_thrust
        self.alt = takeoff_alt
        self.armed = False
        self.mode = "LOITER"
        self.landed = True
        self.t = None
        self.next_hb = 0.0
        self.next_tel = 0.0
        self.tel_period = 1.0 / telemetry_hz
        self.last_sp_t = -math.inf
        self.sp = None  # ("accel", a_enu) | ("att", q_enu, thrust)
        self.setpoints = []  # every setpoint message received
        self.commands = []  # (command, params)
        self.silent = False  # stop sending (heartbeat loss)
        self.reject_offboard = False
        self.hold_target = None

    def custom_mode(self):
        main, sub = MODES[self.mode]
        return (main << 16) | (sub << 24)

    def ack(self, cmd, result):
        self.m.command_ack_send(cmd, result)

    def handle(self, msg, now):
        t = msg.get_type()
        if t == "COMMAND_LONG":
            c = msg.command
            self.commands.append((c, (msg.param1, msg.param2, msg.param3)))
            if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                if msg.param1 == 1.0:
                    self.armed = True
                elif self.landed:
                    self.armed = False
                self.ack(c, 0)
            elif c == mav.MAV_CMD_DO_SET_MODE:
                mode = {v: k for k, v in MODES.items()}.get((int(msg.param2), int(msg.param3)))
                if mode == "OFFBOARD" and (now - self.last_sp_t > 1.0 or self.reject_offboard):
                    self.ack(c, mav.MAV_RESULT_TEMPORARILY_REJECTED)
                elif mode is None:
                    self.ack(c, mav.MAV_RESULT_DENIED)
                else:
                    self.mode = mode
                    self.hold_target = list(self.p)
                    self.ack(c, 0)
            elif c == mav.MAV_CMD_NAV_TAKEOFF:
                if not self.armed:
                    self.ack(c, mav.MAV_RESULT_DENIED)
                else:
                    self.mode, self.landed = "TAKEOFF", False
                    self.ack(c, 0)
            elif c == mav.MAV_CMD_NAV_LAND:
                self.mode = "LAND"
                self.ack(c, 0)
            elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                if msg.param1 == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED and msg.param2 > 0:
                    self.tel_period = msg.param2 / 1e6
                self.ack(c, 0)
            else:
                self.ack(c, mav.MAV_RESULT_UNSUPPORTED)
        elif t in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
            self.setpoints.append(msg)
            self.last_sp_t = now
            if t == "SET_POSITION_TARGET_LOCAL_NED":
                n, e, d = msg.afx, msg.afy, msg.afz
                self.sp = ("accel", (e, n, -d))
            else:
                self.sp = ("att", q_ned_frd_to_enu_flu(tuple(msg.q)), msg.thrust)

    def accel(self):
        if self.mode == "OFFBOARD" and self.sp is not None:
            if self.sp[0] == "accel":
                return self.sp[1]
            _, q, thr = self.sp
            w, x, y, z = q  # body z axis in world: third column of R(q)
            bz = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
            f = thr / self.hover * G
            return (f * bz[0], f * bz[1], f * bz[2] - G)
        # AUTO: first-order to a target at <= 1 m/s
        tgt = list(self.hold_target or self.p)
        if self.mode == "TAKEOFF":
            tgt = [self.p[0], self.p[1], self.alt]
        elif self.mode == "LAND":
            tgt = [self.p[0], self.p[1], -1.0]
        vel = [max(-1.0, min(1.0, 2.0 * (tgt[i] - self.p[i]))) for i in range(3)]
        return tuple(4.0 * (vel[i] - self.v[i]) for i in range(3))

    def step(self, now):
        """Handle input, integrate from the last step to `now`, send what is due."""
        for chunk in self.tr.recv():
            for msg in self.m.parse_buffer(chunk) or ():
                self.handle(msg, now)
        dt = 0.0 if self.t is None else now - self.t
        self.t = now
        if self.mode == "OFFBOARD" and now - self.last_sp_t > 1.0:
            self.mode, self.hold_target = "LOITER", list(self.p)  # PX4 offboard loss -> Hold
        if not self.landed and dt > 0:
            a = self.accel()
            for i in range(3):
                self.v[i] += a[i] * dt
                self.p[i] += self.v[i] * dt
            if self.p[2] <= 0.0:
                self.p[2], self.v = 0.0, [0.0, 0.0, 0.0]
                if self.mode == "LAND":
                    self.landed, self.armed, self.mode = True, False, "LOITER"
        if self.mode == "TAKEOFF" and self.p[2] >= 0.95 * self.alt:
            self.mode, self.hold_target = "LOITER", list(self.p)
        if self.silent:
            return
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            self.m.heartbeat_send(2, 12, 1 | (128 if self.armed else 0) | 28, self.custom_mode(), 4)
            self.m.extended_sys_state_send(0, 1 if self.landed else 2)
        if now >= self.next_tel:
            self.next_tel = now + self.tel_period
            n, e, d = enu_to_ned(tuple(self.p))
            vn, ve, vd = enu_to_ned(tuple(self.v))
            self.m.local_position_ned_send(int(now * 1e3) & 0xFFFFFFFF, n, e, d, vn, ve, vd)
            self.m.attitude_quaternion_send(int(now * 1e3) & 0xFFFFFFFF,
                                            *q_enu_flu_to_ned_frd((1.0, 0.0, 0.0, 0.0)), 0, 0, 0)
            self.m.extended_sys_state_send(0, 1 if self.landed else 2)
