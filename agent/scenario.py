"""Scenario files: the TOML contract of DESIGN.md loaded into frozen, typed objects.

Every problem is reported as one `ScenarioError` whose message names the file, the key and the reason;
the command-line front ends print it on one line and exit with status 2. Nothing here opens a socket or
starts a process: loading a scenario is pure.

Frame: world, z up, metres. Angles in degrees where the key says `_deg`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROLES = ("virtual", "leader", "follower")
SETPOINT_KINDS = ("attitude", "accel")
LOST_ACTIONS = ("hold", "land")
STATE_INTAKES = ("arrival", "tick")  # [comms] state_intake: how parents' states leave Zenoh (agent.bus)
ANTI_WINDUP_MODES = ("none", "conditional", "clamp", "both")
CENTRE_TYPES = ("static", "waypoints", "shuttle")
POSITION_SOURCES = ("local", "global")
MAX_VEHICLE_ID = 250  # vehicle ids are MAVLink system ids, 1..250
LEASE_MS_RANGE = (100, 600_000)  # [network] lease_ms, and `formation router --lease-ms`
KEEP_ALIVE_RANGE = (1, 100)  # [network] keep_alive (keep-alives per lease), and `formation router --keep-alive`


class ScenarioError(ValueError):
    """A scenario file (or an override) that cannot be flown; the message is one line for the user."""


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Control:
    """Formation-tracking gains (eq. 11/12) and the loop that applies them."""

    k: float = 1.0  # default edge weight k_ji, 1/s^2
    gamma: float = 1.2  # derivative gain gamma, s
    zeta: float = 0.0  # integral gain zeta, 1/s (0 = second-order protocol, eq. 11)
    rate_hz: float = 50.0  # control loop rate, Hz
    anti_windup: str = "both"  # "none" | "conditional" | "clamp" | "both" (true = "both", false = "none")
    integral_limit: float = 2.0  # clamp on each axis of the integral action zeta s_i (leader: ki int), m/s^2
    setpoint: str = "attitude"  # "attitude" (SET_ATTITUDE_TARGET, eq. 16) | "accel" (acceleration-only)
    hover_thrust: float = 0.47  # normalised thrust [0, 1] that holds hover (PX4 MPC_THR_HOVER), nominal
    yaw_deg: float = 0.0  # constant yaw setpoint psi, degrees from world x towards y


@dataclass(frozen=True)
class Leader:
    """Eq. 14 gains of a real leader vehicle."""

    kp: float = 4.0  # 1/s^2
    kv: float = 4.0  # 1/s
    ki: float = 0.0  # 1/s^3


@dataclass(frozen=True)
class Limits:
    """Input limits of section 5.1 (eq. 17)."""

    a_z_max: float = 3.0  # vertical acceleration headroom, m/s^2
    a_xy_max: float | None = None  # optional horizontal cap, m/s^2 (the smaller of it and eq. 17 applies)
    tilt_max_deg: float = 35.0  # maximum tilt of the thrust vector from vertical, degrees


@dataclass(frozen=True)
class Comms:
    """Neighbour policy: how old a parent's state may be, and what to do when all parents are lost."""

    stale_after: float | None = None  # s; None = 3 control periods
    lost_after: float = 0.5  # s of extrapolation before a parent counts as lost
    lost_action: str = "hold"  # "hold" (PX4 AUTO.LOITER) | "land"
    max_clock_offset_ms: float = 20.0  # `start` is refused while a parent's clock is further off than this
    # How parents' states from other processes are taken in (agent.bus): "arrival", stamped by a thread as each
    # comes (state age = the transport's delay), or "tick", taken by the control loop at its tick (no thread per
    # parent, ~0.5 % of a core less onboard; the age then includes the wait for the tick).
    state_intake: str = "arrival"
    # When each agent ticks within its period. 0: from its own start (an unrelated phase per process, so a child
    # uses a parent's state after a wait of anything up to a period). > 0: on the shared run clock's grid, the
    # vehicle of rank r in `parents_first` order at r x tick_stagger_ms modulo the period, so a child ticks that
    # many ms after the parents ranked just before it and uses their states of the same period (loop.tick_phase_s).
    tick_stagger_ms: float = 0.0


def parents_first(sc: Scenario) -> list[int]:
    """Vehicle ids in an order that puts parents before their children wherever the digraph allows (Kahn's algorithm,
    ties by scenario order; in a cycle, the vehicle with the fewest parents still to come goes next)."""
    ids = [v.id for v in sc.vehicles]
    parents = {vid: {e.parent for e in sc.parents(vid)} for vid in ids}
    done: set[int] = set()
    out: list[int] = []
    while len(out) < len(ids):
        todo = [vid for vid in ids if vid not in done]
        ready = [vid for vid in todo if parents[vid] <= done]
        nxt = ready[0] if ready else min(todo, key=lambda vid: len(parents[vid] - done))
        out.append(nxt)
        done.add(nxt)
    return out


@dataclass(frozen=True)
class Centre:
    """The formation centre c(t): the (virtual) leader's trajectory, world frame, z up."""

    type: str = "static"
    position: Vec3 = (0.0, 0.0, 0.0)  # static: c; shuttle: the start and end point, m
    points: tuple[tuple[float, float, float, float], ...] = ()  # waypoints: (t_s, x_m, y_m, z_m)
    axis: Vec3 = (1.0, 0.0, 0.0)  # shuttle: direction (normalised on load)
    amplitude: float = 1.0  # shuttle: m
    period: float = 20.0  # shuttle: s
    cycles: float = 2.0  # shuttle: number of periods before it stops


@dataclass(frozen=True)
class Orbit:
    """Time-varying slots: followers evenly spaced on a circle about the centre."""

    radius: float = 1.0  # m
    period: float = 20.0  # s per revolution (counter-clockwise seen from above)
    altitude: float = 0.0  # m above the centre
    duration: float | None = None  # s of orbiting, then the slots freeze; None = forever


@dataclass(frozen=True)
class Formation:
    centre: Centre = Centre()
    orbit: Orbit | None = None


@dataclass(frozen=True)
class Disturbance:
    """Constant disturbances the simulator applies to a vehicle (the controller does not know them)."""

    thrust_scale: float = 1.0  # true thrust / modelled thrust
    mass_scale: float = 1.0  # true mass / modelled mass
    wind: Vec3 = (0.0, 0.0, 0.0)  # air velocity, world frame, m/s (enters the drag)
    wind_force: Vec3 = (0.0, 0.0, 0.0)  # constant external force, world frame, N
    ground_effect: bool = False  # Cheeseman-Bennett per rotor
    thrust_curve_factor: float | None = None  # true THR_MDL_FAC-style curve shape; None = as modelled


@dataclass(frozen=True)
class Frames:
    """How autopilot positions map into the shared world frame (ENU, z up)."""

    geodetic_origin: tuple[float, float, float] | None = None  # (lat deg, lon deg, alt m AMSL) of world 0
    position_source: str = "local"  # "local": LOCAL_POSITION_NED + origin | "global": GLOBAL_POSITION_INT


@dataclass(frozen=True)
class Vehicle:
    id: int
    role: str  # "virtual" | "leader" | "follower"
    slot: Vec3 = (0.0, 0.0, 0.0)  # static offset delta_i from the centre, m (ignored with an orbit)
    start: Vec3 = (0.0, 0.0, 0.0)  # initial position on the ground, world frame, m
    start_yaw_deg: float = 0.0
    origin: Vec3 = (0.0, 0.0, 0.0)  # world position of the autopilot's local-frame origin, m
    orbit_phase_deg: float | None = None  # orbit angle at t = 0; None = evenly spaced by id
    hover_thrust: float | None = None  # per-vehicle MPC_THR_HOVER; None = control.hover_thrust
    mavlink: str | None = None  # agent's MAVLink URL; None = udpin:0.0.0.0:(14540 + id - 1)
    position_source: str | None = None  # "local" | "global"; None = frames.position_source
    disturbance: Disturbance = Disturbance()
    model: dict[str, float] = field(default_factory=dict)  # simulator model overrides (see sim/)


@dataclass(frozen=True)
class Edge:
    parent: int  # "from": the vehicle whose state is used
    child: int  # "to": the vehicle that uses it
    k: float  # weight k_ji, 1/s^2


# `[network] listen` may name a Unix domain socket with this placeholder in its path: each session then listens on a
# socket of its own (the process id and a count of the configs the process built: agent.bus.listen_endpoints), as
# "tcp/127.0.0.1:0" gives each its own port. `formation launch --zenoh-link unix` puts a run's sessions there
# (LOCAL_LISTEN): every process of the run is on this machine, and a Unix socket costs the kernel less than TCP's
# loopback path.
SESSION_PLACEHOLDER = "{session}"
UNIX_PREFIX = "unixsock-stream/"
LOCAL_SOCKET_DIR = "/tmp/zenoh-formation"
LOCAL_LISTEN = f"{UNIX_PREFIX}{LOCAL_SOCKET_DIR}/{SESSION_PLACEHOLDER}.sock"
UNIX_PATH_MAX = 107  # bytes of a socket's path (sockaddr_un.sun_path, 108 with its NUL)
_SESSION_EXPANDED_MAX = len("4194304-999999")  # the widest pid (pid_max) and a generous count


def unix_socket_path(endpoint: str) -> str | None:
    """The file of a `unixsock-stream/PATH[?metadata][#config]` endpoint, None for any other link."""
    if not endpoint.startswith(UNIX_PREFIX):
        return None
    return endpoint.removeprefix(UNIX_PREFIX).split("?", 1)[0].split("#", 1)[0]


@dataclass(frozen=True)
class Network:
    """Zenoh session settings. Defaults are safe on one machine (loopback only)."""

    mode: str = "peer"  # "peer" | "client"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    multicast: bool = True
    multicast_interface: str = "lo"
    lease_ms: int | None = None  # transport/link/tx/lease: silence after which a session is dropped
    keep_alive: int = 4  # transport/link/tx/keep_alive: keep-alive messages per lease
    connect_retry_ms: int | None = None  # connect/retry period_init_ms: redial a lost router / peer this soon


@dataclass(frozen=True)
class Scenario:
    name: str
    fleet: str
    duration: float  # s of the formation phase
    takeoff_altitude: float  # m
    control: Control
    leader: Leader
    limits: Limits
    comms: Comms
    formation: Formation
    network: Network
    vehicles: tuple[Vehicle, ...]
    edges: tuple[Edge, ...]
    sim: dict[str, Any] = field(default_factory=dict)  # simulator settings, read by sim/ only
    frames: Frames = Frames()
    description: str = ""
    path: str = ""  # the file it was loaded from

    def vehicle(self, vid: int) -> Vehicle:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise ScenarioError(f"{self.path}: no vehicle with id {vid}")

    def parents(self, vid: int) -> tuple[Edge, ...]:
        """Edges j -> vid: the neighbourhood N_i of section 2."""
        return tuple(e for e in self.edges if e.child == vid)

    def children(self, vid: int) -> tuple[Edge, ...]:
        return tuple(e for e in self.edges if e.parent == vid)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(v.id for v in self.vehicles)

    @property
    def stale_after_s(self) -> float:
        return self.comms.stale_after if self.comms.stale_after is not None else 3.0 / self.control.rate_hz

    def position_source(self, vid: int) -> str:
        v = self.vehicle(vid)
        return v.position_source or self.frames.position_source

    def hover_thrust(self, vid: int) -> float:
        v = self.vehicle(vid)
        return v.hover_thrust if v.hover_thrust is not None else self.control.hover_thrust


# ---------------------------------------------------------------------------------------------- loading


def load_scenario(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Read, override (`a.b=value`, TOML values) and validate a scenario file."""
    return build_scenario(load_raw(path, overrides), str(path))


def load_raw(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """The file's TOML table with the overrides applied, not yet validated (the launcher writes it out as the
    run's effective scenario, so every process of a run reads exactly the same file)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{p}: cannot read: {exc}") from None
    return _raw(text, str(p), overrides)


def parse_scenario(text: str, source: str = "<scenario>", overrides=()) -> Scenario:
    return build_scenario(_raw(text, source, overrides), source)


def _raw(text: str, source: str, overrides) -> dict:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    for item in overrides:
        apply_override(raw, item, source)
    return raw


def apply_override(raw: dict, item: str, source: str) -> None:
    """Apply `a.b.c=value` to the raw TOML table. The value is parsed as TOML (strings may go bare).

    `vehicles.3.hover_thrust=0.5` addresses the vehicle with id 3.
    """
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"{source}: --set {item!r}: expected key=value")
    try:
        val = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = value.strip()  # a bare word is a string
    parts = key.split(".")
    node: Any = raw
    for i, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            node = _vehicle_by_id(node, part, source, item)
            continue
        if part not in node:
            node[part] = {}
        node = node[part]
        if not isinstance(node, dict | list):
            raise ScenarioError(f"{source}: --set {item!r}: {'.'.join(parts[: i + 1])} is not a table")
    last = parts[-1]
    if isinstance(node, list):
        raise ScenarioError(f"{source}: --set {item!r}: cannot replace a whole vehicle")
    node[last] = val


def _vehicle_by_id(items: list, part: str, source: str, item: str) -> dict:
    try:
        vid = int(part)
    except ValueError:
        raise ScenarioError(f"{source}: --set {item!r}: {part!r} is not a vehicle id") from None
    for v in items:
        if isinstance(v, dict) and v.get("id") == vid:
            return v
    raise ScenarioError(f"{source}: --set {item!r}: no vehicle with id {vid}")


class _Reader:
    """Typed access to one TOML table; records which keys were read so unknown ones can be refused."""

    def __init__(self, table: Any, where: str, source: str):
        if not isinstance(table, dict):
            raise ScenarioError(f"{source}: {where or 'top level'}: expected a table")
        self.t = table
        self.where = where
        self.source = source
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, name: str, reason: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self.key(name)}: {reason}")

    def has(self, name: str) -> bool:
        return name in self.t

    def raw(self, name: str, default: Any = None) -> Any:
        self.seen.add(name)
        return self.t.get(name, default)

    def number(self, name, default=None, *, positive=False, nonneg=False, required=False, lo=None, hi=None):
        self.seen.add(name)
        if name not in self.t:
            if required:
                raise self.fail(name, "missing")
            return default
        v = self.t[name]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(name, f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(name, "must be finite")
        if positive and v <= 0:
            raise self.fail(name, f"must be > 0, got {v:g}")
        if nonneg and v < 0:
            raise self.fail(name, f"must be >= 0, got {v:g}")
        if lo is not None and v < lo:
            raise self.fail(name, f"must be >= {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            raise self.fail(name, f"must be <= {hi:g}, got {v:g}")
        return v

    def integer(self, name, *, required=False, default=None):
        self.seen.add(name)
        if name not in self.t:
            if required:
                raise self.fail(name, "missing")
            return default
        v = self.t[name]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(name, f"expected an integer, got {v!r}")
        return v

    def string(self, name, default=None, *, choices=None, required=False):
        self.seen.add(name)
        if name not in self.t:
            if required:
                raise self.fail(name, "missing")
            return default
        v = self.t[name]
        if not isinstance(v, str):
            raise self.fail(name, f"expected a string, got {v!r}")
        if choices and v not in choices:
            raise self.fail(name, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def boolean(self, name, default=None):
        self.seen.add(name)
        if name not in self.t:
            return default
        v = self.t[name]
        if not isinstance(v, bool):
            raise self.fail(name, f"expected true or false, got {v!r}")
        return v

    def vec(self, name, default=None, n=3, required=False) -> tuple[float, ...] | None:
        self.seen.add(name)
        if name not in self.t:
            if required:
                raise self.fail(name, "missing")
            return default
        v = self.t[name]
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(name, f"expected a list of {n} numbers, got {v!r}")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise self.fail(name, f"expected a list of {n} finite numbers, got {v!r}")
            out.append(float(x))
        return tuple(out)

    def strings(self, name, default=()):
        self.seen.add(name)
        if name not in self.t:
            return default
        v = self.t[name]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise self.fail(name, f"expected a list of strings, got {v!r}")
        return tuple(v)

    def table(self, name) -> _Reader | None:
        self.seen.add(name)
        if name not in self.t:
            return None
        return _Reader(self.t[name], self.key(name), self.source)

    def done(self) -> None:
        unknown = sorted(set(self.t) - self.seen)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


def build_scenario(raw: dict, source: str) -> Scenario:
    """Validate a raw TOML table into a Scenario."""
    top = _Reader(raw, "", source)
    name = top.string("name", required=True)
    fleet = top.string("fleet", default="demo")
    if not fleet or any(c in fleet for c in "/*$?#"):
        raise top.fail("fleet", f"must be a non-empty Zenoh key segment without / * $ ? #, got {fleet!r}")
    duration = top.number("duration", required=True, positive=True)
    takeoff_altitude = top.number("takeoff_altitude", 1.0, positive=True)
    description = top.string("description", "")

    control = _control(top.table("control"), source)
    leader = _leader(top.table("leader"))
    limits = _limits(top.table("limits"))
    comms = _comms(top.table("comms"))
    formation = _formation(top.table("formation"))
    network = _network(top.table("network"))
    frames = _frames(top.table("frames"))
    sim_table = top.raw("sim", {})
    if not isinstance(sim_table, dict):
        raise top.fail("sim", "expected a table")

    vehicles_raw = top.raw("vehicles")
    if not isinstance(vehicles_raw, list) or not vehicles_raw:
        raise top.fail("vehicles", "missing: at least one [[vehicles]] entry is needed")
    vehicles = tuple(_vehicle(_Reader(v, f"vehicles[{i}]", source)) for i, v in enumerate(vehicles_raw))
    seen_ids: set[int] = set()
    for i, v in enumerate(vehicles):
        if v.id in seen_ids:
            raise ScenarioError(f"{source}: vehicles[{i}].id: duplicate id {v.id}")
        seen_ids.add(v.id)
    for role in ("virtual", "leader"):
        which = [v.id for v in vehicles if v.role == role]
        if len(which) > 1:
            raise ScenarioError(f"{source}: vehicles: more than one {role} ({', '.join(map(str, which))})")
    heads = [v.id for v in vehicles if v.role in ("virtual", "leader")]
    if len(heads) > 1:
        raise ScenarioError(f"{source}: vehicles: both a virtual leader and a leader ({heads[0]}, {heads[1]})")

    edges_raw = top.raw("edges", [])
    if not isinstance(edges_raw, list):
        raise top.fail("edges", "expected [[edges]] entries")
    edges = []
    pairs: set[tuple[int, int]] = set()
    for i, e in enumerate(edges_raw):
        r = _Reader(e, f"edges[{i}]", source)
        parent = r.integer("from", required=True)
        child = r.integer("to", required=True)
        k = r.number("k", control.k)
        r.done()
        if k <= 0:
            raise r.fail("k", f"edge weight must be > 0, got {k:g}")
        for end, vid in (("from", parent), ("to", child)):
            if vid not in seen_ids:
                raise r.fail(end, f"unknown vehicle {vid}")
        if parent == child:
            raise r.fail("to", f"self-loop on vehicle {child}")
        if (parent, child) in pairs:
            raise r.fail("to", f"duplicate edge {parent} -> {child}")
        pairs.add((parent, child))
        edges.append(Edge(parent, child, k))
    role_of = {v.id: v.role for v in vehicles}
    for e in edges:
        if role_of[e.child] in ("virtual", "leader"):
            raise ScenarioError(
                f"{source}: edges: {e.parent} -> {e.child}: the {role_of[e.child]} {e.child} takes no input"
            )
    for v in vehicles:
        if v.role == "follower" and not any(e.child == v.id for e in edges):
            raise ScenarioError(f"{source}: vehicles: follower {v.id} has no parent (no edge to {v.id})")
    for i, v in enumerate(vehicles):
        if (v.position_source or frames.position_source) == "global" and frames.geodetic_origin is None:
            where = f"vehicles[{i}].position_source" if v.position_source else "frames.position_source"
            raise ScenarioError(f"{source}: {where}: \"global\" needs frames.geodetic_origin = [lat, lon, alt]")
    top.done()
    return Scenario(
        name=name, fleet=fleet, duration=duration, takeoff_altitude=takeoff_altitude, control=control,
        leader=leader, limits=limits, comms=comms, formation=formation, network=network,
        vehicles=vehicles, edges=tuple(edges), sim=dict(sim_table), description=description, path=source,
        frames=frames,
    )


def _control(r: _Reader | None, source: str) -> Control:
    if r is None:
        return Control()
    d = Control()
    aw = r.raw("anti_windup", d.anti_windup)
    if isinstance(aw, bool):
        aw = "both" if aw else "none"
    if aw not in ANTI_WINDUP_MODES:
        raise r.fail("anti_windup", f"must be true, false or one of {', '.join(ANTI_WINDUP_MODES)}, got {aw!r}")
    c = Control(
        k=r.number("k", d.k, positive=True),
        gamma=r.number("gamma", d.gamma, positive=True),
        zeta=r.number("zeta", d.zeta, nonneg=True),
        rate_hz=r.number("rate_hz", d.rate_hz, lo=1.0, hi=1000.0),
        anti_windup=aw,
        integral_limit=r.number("integral_limit", d.integral_limit, positive=True),
        setpoint=r.string("setpoint", d.setpoint, choices=SETPOINT_KINDS),
        hover_thrust=r.number("hover_thrust", d.hover_thrust, lo=0.05, hi=0.95),
        yaw_deg=r.number("yaw_deg", d.yaw_deg, lo=-180.0, hi=360.0),
    )
    r.done()
    return c


def _leader(r: _Reader | None) -> Leader:
    if r is None:
        return Leader()
    d = Leader()
    out = Leader(kp=r.number("kp", d.kp, positive=True), kv=r.number("kv", d.kv, positive=True),
                 ki=r.number("ki", d.ki, nonneg=True))
    r.done()
    return out


def _limits(r: _Reader | None) -> Limits:
    if r is None:
        return Limits()
    d = Limits()
    out = Limits(a_z_max=r.number("a_z_max", d.a_z_max, positive=True),
                 a_xy_max=r.number("a_xy_max", d.a_xy_max, positive=True),
                 tilt_max_deg=r.number("tilt_max_deg", d.tilt_max_deg, positive=True, hi=89.0))
    r.done()
    return out


def _comms(r: _Reader | None) -> Comms:
    if r is None:
        return Comms()
    d = Comms()
    out = Comms(stale_after=r.number("stale_after", d.stale_after, positive=True),
                lost_after=r.number("lost_after", d.lost_after, positive=True),
                lost_action=r.string("lost_action", d.lost_action, choices=LOST_ACTIONS),
                max_clock_offset_ms=r.number("max_clock_offset_ms", d.max_clock_offset_ms, positive=True),
                state_intake=r.string("state_intake", d.state_intake, choices=STATE_INTAKES),
                tick_stagger_ms=r.number("tick_stagger_ms", d.tick_stagger_ms, nonneg=True))
    if out.stale_after is not None and out.stale_after > out.lost_after:
        raise r.fail("stale_after", f"must not exceed lost_after ({out.lost_after:g} s)")
    r.done()
    return out


def _formation(r: _Reader | None) -> Formation:
    if r is None:
        return Formation()
    c = r.table("centre")
    centre = Centre()
    if c is not None:
        ctype = c.string("type", "static", choices=CENTRE_TYPES)
        d = Centre()
        if ctype == "waypoints":
            pts = c.raw("points")
            if not isinstance(pts, list) or not pts:
                raise c.fail("points", "expected a list of [t, x, y, z]")
            rows = []
            for i, p in enumerate(pts):
                if (not isinstance(p, list) or len(p) != 4
                        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in p)
                        or not all(math.isfinite(x) for x in p)):
                    raise c.fail("points", f"entry {i}: expected [t, x, y, z] of finite numbers, got {p!r}")
                rows.append(tuple(float(x) for x in p))
            for a, b in zip(rows, rows[1:], strict=False):
                if b[0] <= a[0]:
                    raise c.fail("points", f"times must increase, got {a[0]:g} then {b[0]:g}")
            centre = Centre(type=ctype, points=tuple(rows))
        elif ctype == "shuttle":
            axis = c.vec("axis", d.axis)
            n = math.sqrt(sum(x * x for x in axis))
            if n == 0:
                raise c.fail("axis", "must not be zero")
            centre = Centre(type=ctype, position=c.vec("position", d.position), axis=tuple(x / n for x in axis),
                            amplitude=c.number("amplitude", d.amplitude, nonneg=True),
                            period=c.number("period", d.period, positive=True),
                            cycles=c.number("cycles", d.cycles, positive=True))
        else:
            centre = Centre(type=ctype, position=c.vec("position", d.position))
        c.done()
    o = r.table("orbit")
    orbit = None
    if o is not None:
        d = Orbit()
        orbit = Orbit(radius=o.number("radius", d.radius, nonneg=True),
                      period=o.number("period", d.period, positive=True),
                      altitude=o.number("altitude", d.altitude),
                      duration=o.number("duration", d.duration, positive=True))
        o.done()
    r.done()
    return Formation(centre=centre, orbit=orbit)


def _network(r: _Reader | None) -> Network:
    if r is None:
        return Network()
    d = Network()
    out = Network(mode=r.string("mode", d.mode, choices=("peer", "client")),
                  listen=r.strings("listen", d.listen), connect=r.strings("connect", d.connect),
                  multicast=r.boolean("multicast", d.multicast),
                  multicast_interface=r.string("multicast_interface", d.multicast_interface),
                  lease_ms=_int_ms(r, "lease_ms", d.lease_ms, *LEASE_MS_RANGE),
                  keep_alive=int(_int_ms(r, "keep_alive", d.keep_alive, *KEEP_ALIVE_RANGE)),
                  connect_retry_ms=_int_ms(r, "connect_retry_ms", d.connect_retry_ms, 10, 600_000))
    if out.mode == "client" and not out.connect:
        raise r.fail("connect", "client mode needs at least one router endpoint")
    if any(SESSION_PLACEHOLDER in ep for ep in out.connect):
        raise r.fail("connect", f"{SESSION_PLACEHOLDER} names this session's own socket: it is for listen endpoints")
    for ep in out.listen:
        path = unix_socket_path(ep)
        if path is not None:
            widest = path.replace(SESSION_PLACEHOLDER, "0" * _SESSION_EXPANDED_MAX)
            n = len(widest.encode())
            if not path or n > UNIX_PATH_MAX:
                raise r.fail("listen", f"{ep!r}: a Unix socket's path must be 1..{UNIX_PATH_MAX} bytes"
                             + (f" with {SESSION_PLACEHOLDER} expanded" if SESSION_PLACEHOLDER in path else ""))
    r.done()
    return out


def _int_ms(r: _Reader, name: str, default, lo: int, hi: int):
    v = r.integer(name, default=default)
    if v is not None and not lo <= v <= hi:
        raise r.fail(name, f"must be {lo}..{hi}, got {v}")
    return v


def _frames(r: _Reader | None) -> Frames:
    if r is None:
        return Frames()
    d = Frames()
    geo = r.vec("geodetic_origin", None)
    if geo is not None and not (-90.0 <= geo[0] <= 90.0 and -180.0 <= geo[1] <= 180.0 and -1e4 < geo[2] < 1e5):
        raise r.fail("geodetic_origin", f"expected [lat -90..90 deg, lon -180..180 deg, alt m AMSL], got {list(geo)}")
    out = Frames(geodetic_origin=geo, position_source=r.string("position_source", d.position_source,
                                                               choices=POSITION_SOURCES))
    r.done()
    return out




def _vehicle(r: _Reader) -> Vehicle:
    vid = r.integer("id", required=True)
    if not 1 <= vid <= MAX_VEHICLE_ID:
        raise r.fail("id", f"must be 1..{MAX_VEHICLE_ID} (a MAVLink system id), got {vid}")
    role = r.string("role", "follower", choices=ROLES)
    slot = r.vec("slot", (0.0, 0.0, 0.0))
    start = r.vec("start", (0.0, 0.0, 0.0))
    dist = r.table("disturbance")
    disturbance = Disturbance()
    if dist is not None:
        d = Disturbance()
        disturbance = Disturbance(
            thrust_scale=dist.number("thrust_scale", d.thrust_scale, positive=True),
            mass_scale=dist.number("mass_scale", d.mass_scale, positive=True),
            wind=dist.vec("wind", d.wind), wind_force=dist.vec("wind_force", d.wind_force),
            ground_effect=dist.boolean("ground_effect", d.ground_effect),
            thrust_curve_factor=dist.number("thrust_curve_factor", None, lo=0.0, hi=1.0),
        )
        dist.done()
    model = r.raw("model", {})
    if not isinstance(model, dict):
        raise r.fail("model", "expected a table")
    for mk, mv in model.items():
        ok = isinstance(mv, int | float) and not isinstance(mv, bool) and math.isfinite(mv) and mv > 0
        ok = ok or (isinstance(mv, list) and all(isinstance(x, int | float) and x > 0 for x in mv))
        if not ok:
            raise r.fail(f"model.{mk}", f"expected a positive number, got {mv!r}")
    mav = r.string("mavlink", None)
    v = Vehicle(
        id=vid, role=role, slot=slot, start=start,
        start_yaw_deg=r.number("start_yaw_deg", 0.0, lo=-180.0, hi=360.0),
        origin=r.vec("origin", (0.0, 0.0, 0.0)),
        orbit_phase_deg=r.number("orbit_phase_deg", None),
        hover_thrust=r.number("hover_thrust", None, lo=0.05, hi=0.95),
        mavlink=mav, disturbance=disturbance, model=dict(model),
        position_source=r.string("position_source", None, choices=POSITION_SOURCES),
    )
    if role == "virtual" and (dist is not None or model):
        raise r.fail("disturbance" if dist is not None else "model", "a virtual leader has no vehicle")
    r.done()
    return v
