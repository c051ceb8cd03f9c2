"""The simulator's view of a scenario file: one vehicle's model, disturbances and the `[sim]` table.

The simulator reads the TOML itself (it shares no code with `agent`, exactly as PX4 does not), takes the
vehicle with `--id`, the top-level `takeoff_altitude` (PX4's MIS_TAKEOFF_ALT) and the keys below. Every
problem is one `SimConfigError` whose message names the file and the key; `formation-sim` prints it on
one line and exits 2.

World frame ENU (x east, y north, z up), metres. Per-vehicle keys read:
  start = [x, y, z]            initial position on the ground, world, m (the ground plane is at this z)
  start_yaw_deg                initial heading, degrees from world x (east) towards y (north)
  origin = [x, y, z]           world point of the autopilot's local NED origin (where its EKF started)
  disturbance = {...}          thrust_scale (true / modelled thrust), mass_scale (true / modelled mass;
                               inertia unchanged), wind [x, y, z] m/s (air velocity, enters the drag),
                               wind_force [x, y, z] N (constant world force), ground_effect (bool,
                               Cheeseman-Bennett per rotor), thrust_curve_factor 0..1 (true curve
                               f c^2 + (1 - f) c per rotor command c; absent = linear as the controller
                               assumes)
  model = {...}                physics overrides, defaults in brackets (Intel-Aero class):
      mass_kg [1.35]           modelled mass
      arm_m [0.127]            rotor offset along body x and y (quad X: rotors at (+-arm, +-arm))
      rotor_radius_m [0.127]   propeller radius (ground effect)
      rotor_height_m [0.0]     rotor plane above the ground-contact point (ground effect)
      inertia_kg_m2 [[0.015, 0.015, 0.026]]  diagonal inertia, body axes
      k_thrust [5.84e-6]       rotor thrust coefficient, N/(rad/s)^2
      k_torque_ratio [0.016]   rotor drag torque / thrust, m
      omega_max_rad_s [1100]   rotor speed at full command
      motor_tau_s [0.03]       first-order motor time constant
      drag_xy [0.4], drag_z [0.25]   linear body drag on airspeed, N/(m/s)
      angular_damping [0.003]  body angular damping, N m s

`[sim]` table (all optional):
  physics_rate_hz [1000]       physics and rate-loop rate
  attitude_rate_hz [250]       attitude P loop rate (a divisor of the physics rate is used)
  position_rate_hz [100]       acceleration/velocity/position -> attitude loop rate
  telemetry_rate_hz [50]       LOCAL_POSITION_NED and ATTITUDE_QUATERNION default rate
  offboard_loss_timeout_s [1.0]   PX4 COM_OF_LOSS_T
  offboard_loss_action ["hold"]   "hold" | "land" (PX4 COM_OBL_RC_ACT 5 / 4)
  mpc_thr_hover [vehicle hover_thrust, else control.hover_thrust, else 0.5]   PX4 MPC_THR_HOVER
  hover_thrust_estimator [true]   PX4 MPC_USE_HTE
  tilt_max_deg [45]            PX4 MPC_TILTMAX_AIR
  takeoff_speed_m_s [1.5]      PX4 MPC_TKO_SPEED
  land_speed_m_s [0.7]         PX4 MPC_LAND_SPEED
  disarm_land_s [2.0]          PX4 COM_DISARM_LAND
  disarm_preflight_s [10.0]    PX4 COM_DISARM_PRFLT
  home_lat_lon_alt [[47.397742, 8.545594, 488.0]]   geodetic point of the WORLD origin (deg, deg, m AMSL)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

Vec3 = tuple[float, float, float]


class SimConfigError(ValueError):
    """A scenario the simulator cannot fly; the message is one line naming file and key."""


@dataclass(frozen=True)
class Model:
    """Physical parameters of the modelled airframe (what the controller is tuned for)."""

    mass_kg: float = 1.35
    arm_m: float = 0.127
    rotor_radius_m: float = 0.127
    rotor_height_m: float = 0.0
    inertia_kg_m2: Vec3 = (0.015, 0.015, 0.026)
    k_thrust: float = 5.84e-6  # N/(rad/s)^2
    k_torque_ratio: float = 0.016  # m
    omega_max_rad_s: float = 1100.0
    motor_tau_s: float = 0.03
    drag_xy: float = 0.4  # N/(m/s)
    drag_z: float = 0.25  # N/(m/s)
    angular_damping: float = 0.003  # N m s

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.k_thrust * self.omega_max_rad_s**2

    @property
    def hover_thrust(self) -> float:
        """Normalised collective thrust that holds the modelled mass (thrust is linear in command)."""
        return self.mass_kg * 9.80665 / (4.0 * self.rotor_thrust_max_n)


@dataclass(frozen=True)
class Disturbance:
    thrust_scale: float = 1.0
    mass_scale: float = 1.0
    wind_enu_m_s: Vec3 = (0.0, 0.0, 0.0)
    wind_force_enu_n: Vec3 = (0.0, 0.0, 0.0)
    ground_effect: bool = False
    thrust_curve_factor: float | None = None


@dataclass(frozen=True)
class SimSettings:
    physics_rate_hz: float = 1000.0
    attitude_rate_hz: float = 250.0
    position_rate_hz: float = 100.0
    telemetry_rate_hz: float = 50.0
    offboard_loss_timeout_s: float = 1.0
    offboard_loss_action: str = "hold"
    mpc_thr_hover: float = 0.5
    hover_thrust_estimator: bool = True
    tilt_max_deg: float = 45.0
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 0.7
    disarm_land_s: float = 2.0
    disarm_preflight_s: float = 10.0
    home_lat_lon_alt: Vec3 = (47.397742, 8.545594, 488.0)


@dataclass(frozen=True)
class SimConfig:
    vehicle_id: int
    takeoff_altitude_m: float = 1.0
    start_enu_m: Vec3 = (0.0, 0.0, 0.0)
    start_yaw_deg: float = 0.0
    origin_enu_m: Vec3 = (0.0, 0.0, 0.0)
    model: Model = field(default_factory=Model)
    disturbance: Disturbance = field(default_factory=Disturbance)
    settings: SimSettings = field(default_factory=SimSettings)
    source: str = "<config>"


# ------------------------------------------------------------------------------------------- reading


class _Table:
    """Typed access to one TOML table; errors name the file and the dotted key."""

    def __init__(self, table: Any, where: str, source: str):
        if not isinstance(table, dict):
            raise SimConfigError(f"{source}: {where}: expected a table")
        self.t, self.where, self.source = table, where, source

    def fail(self, key: str, reason: str) -> SimConfigError:
        dotted = f"{self.where}.{key}" if self.where else key
        return SimConfigError(f"{self.source}: {dotted}: {reason}")

    def only(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.t) - allowed)
        if unknown:
            raise self.fail(unknown[0], f"unknown key (known: {', '.join(sorted(allowed))})")

    def number(self, key: str, default: float, *, lo: float | None = None, hi: float | None = None,
               positive: bool = False) -> float:
        if key not in self.t:
            return default
        v = self.t[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(key, f"expected a finite number, got {v!r}")
        v = float(v)
        if positive and v <= 0:
            raise self.fail(key, f"must be > 0, got {v:g}")
        if lo is not None and v < lo:
            raise self.fail(key, f"must be >= {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            raise self.fail(key, f"must be <= {hi:g}, got {v:g}")
        return v

    def vec3(self, key: str, default: Vec3, *, positive: bool = False) -> Vec3:
        if key not in self.t:
            return default
        v = self.t[key]
        ok = isinstance(v, list) and len(v) == 3 and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok or (positive and min(v) <= 0):
            kind = "positive" if positive else "finite"
            raise self.fail(key, f"expected a list of 3 {kind} numbers, got {v!r}")
        return (float(v[0]), float(v[1]), float(v[2]))

    def boolean(self, key: str, default: bool) -> bool:
        if key not in self.t:
            return default
        v = self.t[key]
        if not isinstance(v, bool):
            raise self.fail(key, f"expected true or false, got {v!r}")
        return v

    def choice(self, key: str, default: str, choices: tuple[str, ...]) -> str:
        if key not in self.t:
            return default
        v = self.t[key]
        if v not in choices:
            raise self.fail(key, f"must be one of {', '.join(choices)}, got {v!r}")
        return v


_MODEL_SCALARS = ("mass_kg", "arm_m", "rotor_radius_m", "k_thrust", "k_torque_ratio", "omega_max_rad_s",
                  "motor_tau_s", "drag_xy", "drag_z", "angular_damping")


def _model(t: _Table) -> Model:
    t.only(set(_MODEL_SCALARS) | {"inertia_kg_m2", "rotor_height_m"})
    d = Model()
    kw: dict[str, Any] = {k: t.number(k, getattr(d, k), positive=True) for k in _MODEL_SCALARS}
    kw["rotor_height_m"] = t.number("rotor_height_m", d.rotor_height_m, lo=0.0)
    kw["inertia_kg_m2"] = t.vec3("inertia_kg_m2", d.inertia_kg_m2, positive=True)
    return Model(**kw)


def _disturbance(t: _Table) -> Disturbance:
    t.only({"thrust_scale", "mass_scale", "wind", "wind_force", "ground_effect", "thrust_curve_factor"})
    d = Disturbance()
    tcf = None if "thrust_curve_factor" not in t.t else t.number("thrust_curve_factor", 0.0, lo=0.0, hi=1.0)
    return Disturbance(
        thrust_scale=t.number("thrust_scale", d.thrust_scale, positive=True),
        mass_scale=t.number("mass_scale", d.mass_scale, positive=True),
        wind_enu_m_s=t.vec3("wind", d.wind_enu_m_s),
        wind_force_enu_n=t.vec3("wind_force", d.wind_force_enu_n),
        ground_effect=t.boolean("ground_effect", d.ground_effect),
        thrust_curve_factor=tcf,
    )


def _settings(t: _Table, vehicle_hover: float | None) -> SimSettings:
    d = SimSettings()
    t.only(set(SimSettings.__dataclass_fields__))
    s = SimSettings(
        physics_rate_hz=t.number("physics_rate_hz", d.physics_rate_hz, lo=100.0, hi=10000.0),
        attitude_rate_hz=t.number("attitude_rate_hz", d.attitude_rate_hz, lo=50.0, hi=10000.0),
        position_rate_hz=t.number("position_rate_hz", d.position_rate_hz, lo=10.0, hi=10000.0),
        telemetry_rate_hz=t.number("telemetry_rate_hz", d.telemetry_rate_hz, lo=0.1, hi=1000.0),
        offboard_loss_timeout_s=t.number("offboard_loss_timeout_s", d.offboard_loss_timeout_s, lo=0.05, hi=60.0),
        offboard_loss_action=t.choice("offboard_loss_action", d.offboard_loss_action, ("hold", "land")),
        mpc_thr_hover=t.number("mpc_thr_hover", vehicle_hover or d.mpc_thr_hover, lo=0.1, hi=0.8),
        hover_thrust_estimator=t.boolean("hover_thrust_estimator", d.hover_thrust_estimator),
        tilt_max_deg=t.number("tilt_max_deg", d.tilt_max_deg, lo=5.0, hi=89.0),
        takeoff_speed_m_s=t.number("takeoff_speed_m_s", d.takeoff_speed_m_s, positive=True),
        land_speed_m_s=t.number("land_speed_m_s", d.land_speed_m_s, positive=True),
        disarm_land_s=t.number("disarm_land_s", d.disarm_land_s, lo=0.0),
        disarm_preflight_s=t.number("disarm_preflight_s", d.disarm_preflight_s, lo=0.0),
        home_lat_lon_alt=t.vec3("home_lat_lon_alt", d.home_lat_lon_alt),
    )
    lat, lon, _ = s.home_lat_lon_alt
    if not (-89.0 <= lat <= 89.0 and -180.0 <= lon <= 180.0):
        raise t.fail("home_lat_lon_alt", f"latitude/longitude out of range: {lat:g}, {lon:g}")
    if s.attitude_rate_hz > s.physics_rate_hz or s.position_rate_hz > s.physics_rate_hz:
        raise t.fail("attitude_rate_hz", "attitude and position rates must not exceed physics_rate_hz")
    return s


def parse_sim_config(text: str, vehicle_id: int, source: str = "<scenario>") -> SimConfig:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SimConfigError(f"{source}: not valid TOML: {exc}") from None
    top = _Table(raw, "", source)
    takeoff = top.number("takeoff_altitude", 1.0, positive=True) if "takeoff_altitude" in raw else 1.0
    vehicles = raw.get("vehicles")
    if not isinstance(vehicles, list):
        raise SimConfigError(f"{source}: vehicles: missing: at least one [[vehicles]] entry is needed")
    found = [(i, v) for i, v in enumerate(vehicles) if isinstance(v, dict) and v.get("id") == vehicle_id]
    if not found:
        raise SimConfigError(f"{source}: vehicles: no vehicle with id {vehicle_id}")
    index, vraw = found[0]
    v = _Table(vraw, f"vehicles[{index}]", source)
    if vraw.get("role", "follower") == "virtual":
        raise v.fail("role", f"vehicle {vehicle_id} is a virtual leader: there is nothing to simulate")
    # The scenario's hover thrust is PX4's MPC_THR_HOVER: per vehicle, else [control], else PX4's 0.5.
    hover = v.number("hover_thrust", 0.0, lo=0.05, hi=0.95) if "hover_thrust" in vraw else None
    control = raw.get("control", {})
    if hover is None and isinstance(control, dict) and "hover_thrust" in control:
        hover = _Table(control, "control", source).number("hover_thrust", 0.0, lo=0.05, hi=0.95)
    model = _model(_Table(vraw.get("model", {}), f"{v.where}.model", source))
    dist = _disturbance(_Table(vraw.get("disturbance", {}), f"{v.where}.disturbance", source))
    settings = _settings(_Table(raw.get("sim", {}), "sim", source), hover)
    return SimConfig(
        vehicle_id=vehicle_id, takeoff_altitude_m=takeoff,
        start_enu_m=v.vec3("start", (0.0, 0.0, 0.0)),
        start_yaw_deg=v.number("start_yaw_deg", 0.0, lo=-360.0, hi=360.0),
        origin_enu_m=v.vec3("origin", (0.0, 0.0, 0.0)),
        model=model, disturbance=dist, settings=settings, source=source,
    )


def load_sim_config(path: str | Path, vehicle_id: int) -> SimConfig:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SimConfigError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SimConfigError(f"{p}: cannot read: {exc}") from None
    return parse_sim_config(text, vehicle_id, str(p))


# The launcher checks a scenario's simulator sections before it starts anything under this name.
load_vehicle_config = load_sim_config
