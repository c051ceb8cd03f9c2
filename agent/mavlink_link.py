"""The agent's MAVLink link to its autopilot (PX4 or formation-sim): the one place that converts frames.

Frames: the agent's world is ENU (x east, y north, z up), bodies FLU; MAVLink is local NED, bodies FRD.
  NED = (north, east, down) = (y, x, -z) of ENU; p_world = origin + enu(local_ned), where `origin` is the
  world position of the autopilot's local NED origin (scenario `vehicles.origin`). Attitudes:
  q_ned_frd = q_ned<-enu * q_enu_flu * q_flu<-frd (so yaw_ned = 90 deg - yaw_enu, pitch changes sign).
  Position source (scenario `position_source`): "local" (default) takes LOCAL_POSITION_NED + origin;
  "global" takes GLOBAL_POSITION_INT into the tangent plane at the fleet's `frames.geodetic_origin`
  (agent.frames), ignoring the EKF's local origin altogether (outdoor GPS flight).

Protocol, as an onboard computer talks to PX4 (see /work/shared/notes/PX4-MAVLINK.md):
- HEARTBEAT as MAV_TYPE_ONBOARD_CONTROLLER every second; the autopilot is the first sender of a
  HEARTBEAT with autopilot != INVALID (its sysid/compid are then the targets).
- SET_MESSAGE_INTERVAL for LOCAL_POSITION_NED and ATTITUDE_QUATERNION at >= 50 Hz once it is seen.
- Commands (COMMAND_LONG) never block: `command()` records them, `poll()` retransmits every 0.5 s (run
  clock) up to 5 times until a COMMAND_ACK; results land in `results[cmd] = (result, t)` (-1 = timeout).
  A mode change (DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH) supersedes the others still
  unanswered (-2): a retransmitted Hold must not land after a newer Land and undo it.
- Setpoints: SET_ATTITUDE_TARGET (q body FRD -> NED, normalised thrust, body rates ignored) or
  SET_POSITION_TARGET_LOCAL_NED acceleration only (type_mask 0xC3F, NED, without gravity). A non-finite
  or out-of-range setpoint is refused (returns False, counted in `refused`) and never sent.
- No autopilot HEARTBEAT for > 1.5 s (run clock) -> `failsafe` = "autopilot_lost"; the agent stops
  commanding until it comes back.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mav

from agent import mavlink_codec as codec
from agent.frames import TangentPlane, global_position_int_to_world

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

# PX4 custom modes as (main, sub) small integers (DO_SET_MODE param2/param3).
OFFBOARD = (6, 0)
AUTO_TAKEOFF = (4, 2)
AUTO_LOITER = (4, 3)
AUTO_LAND = (4, 6)
MODE_NAMES = {(1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (5, 0): "ACRO", (6, 0): "OFFBOARD",
              (7, 0): "STABILIZED", (4, 1): "AUTO.READY", (4, 2): "AUTO.TAKEOFF", (4, 3): "AUTO.LOITER",
              (4, 4): "AUTO.MISSION", (4, 5): "AUTO.RTL", (4, 6): "AUTO.LAND"}

LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4

ACK_TIMEOUT_S = 0.5
ACK_TRIES = 5
TIMEOUT = -1  # our result code: no COMMAND_ACK after ACK_TRIES
SUPERSEDED = -2  # our result code: a newer mode change was asked before this one was answered
# Commands that each set the flight mode: the newest one is what the agent wants. An older one still being
# retransmitted (its ack late on a loaded link) would reach the autopilot after the newer one and win.
MODE_COMMANDS = frozenset({mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND,
                           mav.MAV_CMD_NAV_RETURN_TO_LAUNCH})
ACCEL_LIMIT_MPS2 = 50.0  # refuse acceleration setpoints beyond this (a bug, not a command)
ATT_MASK_IGNORE_RATES = 1 | 2 | 4
ACCEL_ONLY_MASK = 0xC3F

_S = math.sqrt(0.5)
Q_NED_ENU: Quat = (0.0, _S, _S, 0.0)  # rotates ENU coordinates into NED (180 deg about (1, 1, 0)/sqrt 2)
Q_FLU_FRD: Quat = (0.0, 1.0, 0.0, 0.0)  # FRD body coordinates into FLU (180 deg about x)


def enu_to_ned(v: Vec3) -> Vec3:
    return (v[1], v[0], -v[2])


ned_to_enu = enu_to_ned  # the swap is its own inverse


def q_enu_flu_to_ned_frd(q: Quat) -> Quat:
    """Attitude body FLU -> world ENU  to  body FRD -> local NED (w >= 0): Q_NED_ENU * q * Q_FLU_FRD.

    Multiplied out (every received attitude and every setpoint goes through it): with s = sqrt(1/2) the
    product is -s (w + z, x + y, x - y, w - z), and w >= 0 flips the sign. Both factors are 180-degree turns, so
    conj(Q_NED_ENU) * q * conj(Q_FLU_FRD), the way back, is the same product: one function serves both ways
    (tests/test_agent_link.py checks it against the quaternion products)."""
    w, x, y, z = q
    s = _S if w + z >= 0.0 else -_S
    return (s * (w + z), s * (x + y), s * (x - y), s * (w - z))


q_ned_frd_to_enu_flu = q_enu_flu_to_ned_frd  # body FRD -> local NED  to  body FLU -> world ENU (w >= 0)


def yaw_enu_from_q(q: Quat) -> float:
    """Heading of body x from world x towards y, rad (ZYX yaw of an ENU/FLU quaternion)."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _finite(*xs: float) -> bool:
    isfinite = math.isfinite
    for x in xs:
        if not isfinite(x):
            return False
    return True


class _Writer:
    """The file-like object pymavlink writes packed messages to."""

    def __init__(self, transport):
        self.transport = transport

    def write(self, data: bytes) -> None:
        self.transport.send(bytes(data))


class MavlinkLink:
    """Telemetry in (world ENU), commands and setpoints out. Call `poll(now)` once per tick."""

    def __init__(self, transport, clock, *, sysid: int, origin: Vec3 = (0.0, 0.0, 0.0),
                 compid: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER, telemetry_hz: float = 50.0,
                 heartbeat_timeout_s: float = 1.5, position_source: str = "local",
                 geodetic_origin: Vec3 | None = None):
        self.transport = transport
        self.clock = clock
        self.origin = origin
        if position_source not in ("local", "global"):
            raise ValueError(f"position_source must be local or global, got {position_source!r}")
        if position_source == "global" and geodetic_origin is None:
            raise ValueError("position_source global needs a geodetic origin")
        self.position_source = position_source
        self.plane = TangentPlane(geodetic_origin) if position_source == "global" else None
        self.mav = mav.MAVLink(_Writer(transport), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.telemetry_hz = max(50.0, telemetry_hz)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.t_start = clock.now()
        self.target_system = 0  # 0 = broadcast until the autopilot is seen
        self.target_component = 0
        self.autopilot_seen = False
        self.last_hb_t: float | None = None
        self._next_hb_t = -math.inf
        # Telemetry, world ENU / FLU; None until received.
        self.p_world: Vec3 | None = None
        self.v_world: Vec3 | None = None
        self.t_pos: float | None = None
        self.q_world: Quat | None = None
        self.t_att: float | None = None
        self.armed = False
        self.main_mode = 0
        self.sub_mode = 0
        self.landed_state = LANDED_UNDEFINED
        self.failsafe: str | None = None
        # Commands.
        self._pending: dict[int, list] = {}  # cmd -> [params, first_t, last_t, tries]
        self.results: dict[int, tuple[int, float]] = {}
        self.refused = 0
        self.sent_setpoints = 0
        self.rx_messages = 0
        self.rx_errors = 0
        # A frameless pipe (the lockstep's in-memory one) carries MAVLink messages unframed as well as datagrams:
        # (msg_id, source system, source component, seq, payload at full length). The fast path's setpoints go
        # out that way; the rest is framed by pymavlink as on any link.
        self.frameless = bool(getattr(transport, "frameless", False))

    # ------------------------------------------------------------------------------------- receiving

    @property
    def fast(self) -> bool:
        """True when the hot messages skip pymavlink (agent.mavlink_codec): C CRC present, no signing."""
        return codec.FAST and not self.mav.signing.sign_outgoing

    def poll(self, now: float) -> None:
        """Read everything pending, send the heartbeat when due, retransmit unanswered commands."""
        fast = self.fast
        for chunk in self.transport.recv():
            if type(chunk) is tuple:  # an unframed message of a frameless pipe
                msg_id, src, comp, seq, payload = chunk
                spec = codec.RX.get(msg_id) if fast else None
                if spec is not None:
                    base = spec[2]
                    self._handle_fast(msg_id, src, comp, None if base is None else base.unpack_from(payload), now)
                    continue
                # Anything else as the frame it would have been, for pymavlink to judge (signing, other ids).
                cls = mav.mavlink_map.get(msg_id)
                if cls is None:
                    self.rx_errors += 1
                    continue
                chunk = codec.frame(seq, src, comp, msg_id, cls.crc_extra, payload)
            if fast and self.mav.buf_len() == 0:  # no partial frame waiting in pymavlink's parser
                frames, off = codec.split(chunk)
                for msg_id, src, comp, fields in frames:
                    self._handle_fast(msg_id, src, comp, fields, now)
                if off == len(chunk):
                    continue
                chunk = chunk[off:]
            try:
                msgs = self.mav.parse_buffer(chunk)
            except Exception:  # pymavlink raises on CRC/format problems even when robust
                self.rx_errors += 1
                continue
            for m in msgs or ():
                self._handle(m, now)
        if now >= self._next_hb_t:
            self._next_hb_t = now + 1.0
            self.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                    mav.MAV_STATE_ACTIVE)
        for cmd, pend in list(self._pending.items()):
            params, _first, last, tries = pend
            if now - last >= ACK_TIMEOUT_S:
                if tries >= ACK_TRIES:
                    del self._pending[cmd]
                    self.results[cmd] = (TIMEOUT, now)
                else:
                    pend[2], pend[3] = now, tries + 1
                    self._send_command(cmd, params, confirmation=tries)
        if self.autopilot_seen and self.last_hb_t is not None:
            lost = now - self.last_hb_t > self.heartbeat_timeout_s
            if lost and self.failsafe is None:
                self.failsafe = "autopilot_lost"
            elif not lost and self.failsafe == "autopilot_lost":
                self.failsafe = None

    def _handle_fast(self, msg_id: int, src: int, comp: int, f: tuple | None, now: float) -> None:
        """A message from agent.mavlink_codec.split: the same effect as `_handle` on it."""
        self.rx_messages += 1
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:  # fields in wire order: custom_mode, type, autopilot, base_mode
            self._on_heartbeat(f[2], f[1], src, comp, f[0], f[3], now)
            return
        if f is None or (self.autopilot_seen and src != self.target_system):
            return
        if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self._on_local_position(f[1], f[2], f[3], f[4], f[5], f[6], now)
        elif msg_id == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self._on_attitude((f[1], f[2], f[3], f[4]), now)
        elif msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.landed_state = f[1]
        elif msg_id == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self._on_global_position(f[1], f[2], f[3], f[5], f[6], f[7], now)

    # The telemetry handlers both receive paths (`_handle`, `_handle_fast`) share.
    def _on_heartbeat(self, autopilot: int, mav_type: int, src_sys: int, src_comp: int, custom_mode: int,
                      base_mode: int, now: float) -> None:
        if autopilot == mav.MAV_AUTOPILOT_INVALID or mav_type == mav.MAV_TYPE_GCS:
            return  # a GCS or another companion, not our autopilot
        if not self.autopilot_seen:
            self.autopilot_seen = True
            self.target_system, self.target_component = src_sys, src_comp
            self.request_telemetry(now)
        elif src_sys != self.target_system:
            return
        self.last_hb_t = now
        self.main_mode, self.sub_mode = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        self.armed = bool(base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def _on_local_position(self, x: float, y: float, z: float, vx: float, vy: float, vz: float, now: float) -> None:
        if self.plane is None and _finite(x, y, z, vx, vy, vz):
            o = self.origin
            self.p_world = (o[0] + y, o[1] + x, o[2] - z)
            self.v_world = (vy, vx, -vz)
            self.t_pos = now

    def _on_attitude(self, q: Quat, now: float) -> None:
        if _finite(*q):
            self.q_world = q_ned_frd_to_enu_flu(q)
            self.t_att = now

    def _on_global_position(self, lat: int, lon: int, alt: int, vx: int, vy: int, vz: int, now: float) -> None:
        if self.plane is not None and (lat or lon):  # 0, 0: no fix yet
            self.p_world, self.v_world = global_position_int_to_world(self.plane, lat, lon, alt, vx, vy, vz)
            self.t_pos = now

    def _handle(self, m, now: float) -> None:
        mid = m.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_BAD_DATA:
            self.rx_errors += 1
            return
        self.rx_messages += 1
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(m.autopilot, m.type, m.get_srcSystem(), m.get_srcComponent(), m.custom_mode,
                               m.base_mode, now)
            return
        if self.autopilot_seen and m.get_srcSystem() != self.target_system:
            return
        if mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self._on_global_position(m.lat, m.lon, m.alt, m.vx, m.vy, m.vz, now)
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self._on_local_position(m.x, m.y, m.z, m.vx, m.vy, m.vz, now)
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self._on_attitude((m.q1, m.q2, m.q3, m.q4), now)
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.landed_state = m.landed_state
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_ACK:
            if m.result == mav.MAV_RESULT_IN_PROGRESS:
                if m.command in self._pending:
                    self._pending[m.command][2] = now  # still working: do not retransmit yet
                return
            pend = self._pending.pop(m.command, None)
            if pend is not None:
                self.results[m.command] = (m.result, now)
                if m.result == mav.MAV_RESULT_ACCEPTED:
                    self._assume_mode(m.command, pend[0])

    def _assume_mode(self, cmd: int, params) -> None:
        """An accepted mode change is believed at once; the next 1 Hz HEARTBEAT confirms or corrects it.
        Without this, a decision taken before that heartbeat would read the old mode."""
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            self.main_mode, self.sub_mode = int(params[1]), int(params[2])
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            self.main_mode, self.sub_mode = AUTO_TAKEOFF
        elif cmd == mav.MAV_CMD_NAV_LAND:
            self.main_mode, self.sub_mode = AUTO_LAND

    # ------------------------------------------------------------------------------------- state

    def connected(self, now: float) -> bool:
        return self.last_hb_t is not None and now - self.last_hb_t <= self.heartbeat_timeout_s

    def telemetry_ok(self, now: float, max_age_s: float = 0.2) -> bool:
        """Autopilot connected and position + attitude younger than max_age_s: the agent is `ready`."""
        return (self.connected(now) and self.t_pos is not None and now - self.t_pos <= max_age_s
                and self.t_att is not None and now - self.t_att <= max_age_s)

    @property
    def mode(self) -> tuple[int, int]:
        return (self.main_mode, self.sub_mode if self.main_mode == 4 else 0)

    @property
    def mode_name(self) -> str:
        if not self.autopilot_seen:
            return "none"
        return MODE_NAMES.get(self.mode, f"{self.main_mode}.{self.sub_mode}")

    @property
    def in_air(self) -> bool:
        return self.landed_state in (LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING)

    def yaw_enu(self) -> float:
        return yaw_enu_from_q(self.q_world) if self.q_world is not None else 0.0

    # ------------------------------------------------------------------------------------- commands

    def _send_command(self, cmd: int, params, confirmation: int = 0) -> None:
        self.mav.command_long_send(self.target_system, self.target_component, cmd, confirmation, *params)

    def command(self, cmd: int, params=(0.0,) * 7, now: float | None = None) -> None:
        """Send COMMAND_LONG `cmd` now and keep retransmitting until acknowledged (see `results`)."""
        now = self.clock.now() if now is None else now
        params = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self.results.pop(cmd, None)
        if cmd in MODE_COMMANDS:
            for other in MODE_COMMANDS.intersection(self._pending):
                if other != cmd:
                    del self._pending[other]
                    self.results[other] = (SUPERSEDED, now)
        self._pending[cmd] = [params, now, now, 1]
        self._send_command(cmd, params)

    def pending(self, cmd: int) -> bool:
        return cmd in self._pending

    @property
    def mode_change_pending(self) -> bool:
        """A mode change not yet answered: until its ack, `mode` is still the one before it (it is believed on the
        ack, `_assume_mode`), whatever the autopilot has done meanwhile."""
        return any(cmd in self._pending for cmd in MODE_COMMANDS)

    def result(self, cmd: int) -> int | None:
        """MAV_RESULT of the last `cmd` (TIMEOUT = -1, SUPERSEDED = -2), None while waiting or never sent."""
        r = self.results.get(cmd)
        return None if r is None else r[0]

    def request_telemetry(self, now: float) -> None:
        interval_us = 1e6 / self.telemetry_hz
        # Two SET_MESSAGE_INTERVALs would share one command id in `_pending`: send the first one plain.
        self._send_command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                                              interval_us, 0, 0, 0, 0, 0))
        pos_msg = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        if self.plane is not None:
            self._send_command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (pos_msg, interval_us, 0, 0, 0, 0, 0))
            pos_msg = mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
        self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (pos_msg, interval_us, 0, 0, 0, 0, 0), now)

    def arm(self, now: float | None = None) -> None:
        self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), now)

    def disarm(self, now: float | None = None) -> None:
        self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), now)

    def set_mode(self, mode: tuple[int, int], now: float | None = None) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.command(mav.MAV_CMD_DO_SET_MODE, (base, mode[0], mode[1]), now)

    def takeoff(self, altitude_m: float, now: float | None = None) -> None:
        """NAV_TAKEOFF. PX4 reads param7 as AMSL; NaN means MIS_TAKEOFF_ALT, which we set first."""
        self.mav.param_set_send(self.target_system, self.target_component, b"MIS_TAKEOFF_ALT",
                                float(altitude_m), mav.MAV_PARAM_TYPE_REAL32)
        nan = math.nan
        self.command(mav.MAV_CMD_NAV_TAKEOFF, (nan, 0.0, 0.0, nan, nan, nan, nan), now)

    def land(self, now: float | None = None) -> None:
        nan = math.nan
        self.command(mav.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan), now)

    # ------------------------------------------------------------------------------------- setpoints

    def _time_boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self.t_start) * 1e3) & 0xFFFFFFFF

    def send_attitude(self, q_enu_flu: Quat, thrust: float, now: float) -> bool:
        """SET_ATTITUDE_TARGET from a body FLU -> world ENU quaternion and a normalised thrust [0, 1]."""
        if not (_finite(*q_enu_flu) and _finite(thrust)) or not 0.0 <= thrust <= 1.0:
            self.refused += 1
            return False
        qw, qx, qy, qz = q_enu_flu
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(n - 1.0) > 0.01:
            self.refused += 1
            return False
        q = q_enu_flu_to_ned_frd((qw / n, qx / n, qy / n, qz / n))
        if self.fast:
            self._send_fast(codec.SET_ATTITUDE_TARGET, codec.attitude_target_payload(
                self._time_boot_ms(now), self.target_system, self.target_component, ATT_MASK_IGNORE_RATES, q,
                0.0, 0.0, 0.0, thrust))
        else:
            self.mav.set_attitude_target_send(self._time_boot_ms(now), self.target_system, self.target_component,
                                              ATT_MASK_IGNORE_RATES, q, 0.0, 0.0, 0.0, thrust)
        self.sent_setpoints += 1
        return True

    def send_accel(self, a_enu: Vec3, now: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED, acceleration only (kinematic, without gravity), world ENU in."""
        if not _finite(*a_enu) or max(abs(a_enu[0]), abs(a_enu[1]), abs(a_enu[2])) > ACCEL_LIMIT_MPS2:
            self.refused += 1
            return False
        an, ae, ad = enu_to_ned(a_enu)
        if self.fast:
            zero = (0.0, 0.0, 0.0)
            self._send_fast(codec.SET_POSITION_TARGET_LOCAL_NED, codec.position_target_payload(
                self._time_boot_ms(now), self.target_system, self.target_component, mav.MAV_FRAME_LOCAL_NED,
                ACCEL_ONLY_MASK, zero, zero, (an, ae, ad), 0.0, 0.0))
        else:
            self.mav.set_position_target_local_ned_send(
                self._time_boot_ms(now), self.target_system, self.target_component, mav.MAV_FRAME_LOCAL_NED,
                ACCEL_ONLY_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, an, ae, ad, 0.0, 0.0)
        self.sent_setpoints += 1
        return True

    def _send_fast(self, cls, payload: bytes) -> None:
        """Frame a packed payload with this link's sequence number and ids (what pymavlink's send does); on a
        frameless pipe, hand it across unframed."""
        m = self.mav
        if self.frameless:
            self.transport.send_message(cls.id, m.srcSystem, m.srcComponent, m.seq, payload)
        else:
            self.transport.send(codec.frame(m.seq, m.srcSystem, m.srcComponent, cls.id, cls.crc_extra, payload))
        m.seq = (m.seq + 1) & 0xFF

    def close(self) -> None:
        close = getattr(self.transport, "close", None)
        if close is not None:
            close()


def link_frame_options(scenario, vid: int) -> dict:
    """The MavlinkLink keyword arguments that place vehicle `vid` in the scenario's world frame."""
    v = scenario.vehicle(vid)
    return {"origin": v.origin, "position_source": scenario.position_source(vid),
            "geodetic_origin": scenario.frames.geodetic_origin}
