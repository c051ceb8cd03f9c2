"""Wire format v1 (DESIGN.md "Wire format"): msgpack maps, one message per Zenoh sample.

State, key `formation/<fleet>/vehicle/<id>/state`, at the control rate:
    {"ver": 1, "id": int, "seq": int >= 0, "t": float (run clock, s: when the sample was published; p and vel
     are the newest telemetry, read at the start of that control tick),
     "p": [x, y, z] (world ENU, m), "vel": [vx, vy, vz] (m/s), "acc": [ax, ay, az] (m/s^2, optional),
     "phase": str, "run": int (optional)}
  `run` is a random 31-bit number drawn once per sender process: it tells a restarted sender (new run,
  seq from 0) from a late message of the old one. Senders that do not set it are still accepted.
  Extra keys are ignored (forward compatibility).
  A receiver rejects, counts by reason and never raises on:
    "decode"     not msgpack                      "not_map"   not a map
    "version"    ver != 1                          "id"        id != the id in the key
    "field"      a key missing or of the wrong type (p/vel/acc must be 3 numbers, seq an int, phase a str)
    "non_finite" NaN or inf anywhere               "range"     |p_k| > 1e4 m, |v_k| > 100 m/s, |a_k| > 1e3 m/s^2
                                                               (per component) or seq < 0
    "seq"        seq not newer than the last accepted one of the same sender run. A message of another run
                 is accepted only with a newer t than the last accepted (a restart); without `run`, a
                 lower seq with a newer t is taken as a restart too.

Command, key `formation/<fleet>/cmd` (operator broadcasts, `formation cmd ...`):
    {"ver": 1, "cmd": "takeoff"|"start"|"land"|"hold"|"goto", "cid": str (unique per command),
     "t": float (sender's run clock), "start_t": float (start: absolute run time of formation t = 0),
     "target": [x, y, z] (goto: world ENU, m), "duration": float (goto, s, optional),
     "to": [ids] (optional: only these vehicles act; absent = everyone)}
  Rejections as for the state, under "cmd_<reason>"; "cmd_field" also covers an unknown cmd, a start
  without start_t and a goto without target.

Status, key `formation/<fleet>/vehicle/<id>/status`, ~2 Hz and at once after each command:
    {"ver": 1, "id": int, "t": float, "role": str, "phase": str, "armed": bool, "mode": str,
     "failsafe": str | None, "ready": bool, "degraded": str | None (lost_action in force),
     "ack": cid | None (last command handled), "ack_result": str ("ok" | "ignored: why"),
     "last_cmd": command map | None (what the agent acts on: late joiners adopt it),
     "formation_t": float | None, "start_t": float | None,
     "loop": {"rate_hz", "jitter_ms_p99", "deadline_misses", "ticks"},
     "comms": {"rejected": {reason: n}, "state_age_ms": {"p50", "p99", "max"},
               "parents": {"ok": n, "stale": n, "lost": n}},
     "saturated_ticks": int, "refused_setpoints": int,
     "clock": {"offset_ms": {parent id (str): ms | None}, "rtt_ms": {parent id (str): ms | None},
               "max_abs_offset_ms": ms | None, "bound_ms": ms}}
  Jitter and ages are run-clock milliseconds (equal to wall ms at speed 1).
  `clock.offset_ms` is each parent's run clock minus this agent's (NTP-style ping of the parent's
  `.../vehicle/<id>/clock` queryable, minimum-rtt of the last 8; None = not measured in the last 10 s);
  a `start` is acked "ignored: clock offset to vehicle J is ... ms, beyond comms.max_clock_offset_ms ..."
  while any |offset| - rtt/2 (the NTP lower bound) exceeds `bound_ms` (comms.max_clock_offset_ms, default 20).
"""

from __future__ import annotations

import math
import random
from collections import Counter
from dataclasses import dataclass
from typing import Any, NamedTuple

import msgpack

VERSION = 1
P_MAX_M = 1e4
V_MAX_MPS = 100.0
A_MAX_MPS2 = 1e3
COMMANDS = ("takeoff", "start", "land", "hold", "goto")

Vec3 = tuple[float, float, float]


class State(NamedTuple):
    """One accepted state sample (world ENU, SI). Immutable; a NamedTuple rather than a frozen dataclass
    because one is built per received sample (a frozen dataclass's __init__ costs ~4x as much)."""

    id: int
    seq: int
    t: float  # sender's run clock, s
    p: Vec3  # m
    vel: Vec3  # m/s
    acc: Vec3 | None  # m/s^2
    phase: str
    run: int | None


@dataclass(frozen=True, slots=True)
class Command:
    cmd: str
    cid: str
    t: float  # sender's run clock, s
    start_t: float | None = None  # start: run time at which formation time is 0, s
    target: Vec3 | None = None  # goto: world ENU, m
    duration: float | None = None  # goto: s
    to: tuple[int, ...] | None = None  # addressees; None = all

    def to_map(self) -> dict[str, Any]:
        m: dict[str, Any] = {"ver": VERSION, "cmd": self.cmd, "cid": self.cid, "t": self.t}
        if self.start_t is not None:
            m["start_t"] = self.start_t
        if self.target is not None:
            m["target"] = list(self.target)
        if self.duration is not None:
            m["duration"] = self.duration
        if self.to is not None:
            m["to"] = list(self.to)
        return m

    def for_vehicle(self, vid: int) -> bool:
        return self.to is None or vid in self.to


class Rejections:
    """Counts of rejected messages by reason (never raises)."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def add(self, reason: str) -> None:
        self.counts[reason] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


class StateEncoder:
    """Builds this vehicle's state messages: one reused Packer, seq counting up from 0, one run id."""

    def __init__(self, vid: int, run: int | None = None):
        self.vid = vid
        self.seq = 0
        self.run = random.getrandbits(31) if run is None else run
        self._packer = msgpack.Packer()

    def encode(self, t: float, p: Vec3, vel: Vec3, acc: Vec3 | None = None, phase: str = "") -> bytes:
        m = {"ver": VERSION, "id": self.vid, "seq": self.seq, "t": t, "p": p, "vel": vel, "phase": phase,
             "run": self.run}
        if acc is not None:
            m["acc"] = acc
        self.seq += 1
        return self._packer.pack(m)  # tuples pack as msgpack arrays


def _num(x: Any) -> bool:
    t = type(x)
    if t is float or t is int:  # the common case, decided without isinstance (hot: 9 calls per state)
        return True
    return isinstance(x, int | float) and not isinstance(x, bool)


def _vec_reason(v: Any, limit: float) -> Vec3 | str:
    """A 3-vector within +-limit, or the reason it is not ("field", "range", "non_finite")."""
    if not isinstance(v, list | tuple) or len(v) != 3:
        return "field"
    x, y, z = v
    if not (_num(x) and _num(y) and _num(z)):
        return "field"
    x, y, z = float(x), float(y), float(z)
    if not (-limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit):
        # NaN fails every comparison: tell it (and inf) from a finite value out of range
        return "range" if math.isfinite(x) and math.isfinite(y) and math.isfinite(z) else "non_finite"
    return (x, y, z)


def _vec(m: dict, key: str, limit: float, rej: Rejections, prefix: str = "") -> Vec3 | None | bool:
    """A 3-vector within +-limit, or False after counting the reason."""
    v = _vec_reason(m.get(key), limit)
    if type(v) is str:
        rej.add(prefix + v)
        return False
    return v


def _vec_fast(v: Any, limit: float) -> Vec3 | None:
    """The common case of `_vec` (a list of three floats within +-limit) without counting: None otherwise, and
    `_vec` then decides and counts the reason. A NaN fails the comparisons, so it goes the long way too."""
    if type(v) is list and len(v) == 3:
        x, y, z = v
        if (type(x) is float and type(y) is float and type(z) is float
                and -limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit):
            return (x, y, z)
    return None


def _unpack_reason(data: bytes) -> dict | str:
    """The v1 message map in data, or the reason it is not one ("decode", "not_map", "version")."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:  # msgpack raises several types on garbage; all mean the same here
        return "decode"
    if not isinstance(m, dict):
        return "not_map"
    if m.get("ver") != VERSION or isinstance(m.get("ver"), bool):
        return "version"
    return m


def _unpack(data: bytes, rej: Rejections, prefix: str = "") -> dict | None:
    m = _unpack_reason(data)
    if type(m) is str:
        rej.add(prefix + m)
        return None
    return m


def _check_state(key_id: int, data: bytes) -> State | str:
    """Everything about a state sample that depends on the payload and its key alone: the State, or the reason
    it is rejected. The same for every receiver (the sequence check against the sender's last accepted sample
    is each receiver's own: StateValidator.decode)."""
    m = _unpack_reason(data)
    if type(m) is str:
        return m
    # Exact type tests: msgpack gives exactly int, bool, float, str, ... (no subclasses), so `type(x) is int`
    # is "an int and not a bool" (the isinstance pair of the command checks) at a third of the cost.
    vid = m.get("id")
    if type(vid) is not int or vid != key_id:
        return "id"
    seq, t, phase, run = m.get("seq"), m.get("t"), m.get("phase", ""), m.get("run")
    if (type(seq) is not int or not _num(t) or type(phase) is not str
            or (run is not None and type(run) is not int)):
        return "field"
    t = float(t)
    if not math.isfinite(t):
        return "non_finite"
    if seq < 0:
        return "range"
    p = _vec_fast(m.get("p"), P_MAX_M) or _vec_reason(m.get("p"), P_MAX_M)
    if type(p) is str:
        return p
    v = _vec_fast(m.get("vel"), V_MAX_MPS) or _vec_reason(m.get("vel"), V_MAX_MPS)
    if type(v) is str:
        return v
    a = m.get("acc")
    if a is not None:
        a = _vec_fast(a, A_MAX_MPS2) or _vec_reason(a, A_MAX_MPS2)
        if type(a) is str:
            return a
    return State(vid, seq, t, p, v, a, phase, run)  # type: ignore[arg-type]


# The last payload checked per sender id and its result (State or reason), shared by every StateValidator of
# this process. The in-process hub hands one bytes object to all of a sender's children (~2.5 each in the
# benchmark fleets), so each payload is unpacked and checked once, not once per child. Only an exact `bytes`
# object is remembered (immutable: the same object is the same payload, and the slot keeps it alive, so its
# id cannot be reused); over Zenoh every sample is a new object and this is one missed lookup.
_checked: dict[int, tuple[bytes, State | str]] = {}


class StateValidator:
    """Decodes and validates state samples; remembers (run, seq, t) of the last accepted per sender."""

    def __init__(self, rejections: Rejections | None = None):
        self.rejected = rejections if rejections is not None else Rejections()
        self._last: dict[int, tuple[int | None, int, float]] = {}

    def decode(self, key_id: int, data: bytes) -> State | None:
        slot = _checked.get(key_id)
        if slot is not None and slot[0] is data:
            st = slot[1]
        else:
            st = _check_state(key_id, data)
            if type(data) is bytes:
                _checked[key_id] = (data, st)
        if type(st) is str:
            self.rejected.add(st)
            return None
        vid, seq, t, run = st.id, st.seq, st.t, st.run
        last = self._last.get(vid)
        if last is not None:
            lrun, lseq, lt = last
            if run is not None and lrun is not None and run != lrun:
                ok = t > lt  # another run: only a newer one (a restart), never a late message of an old one
            else:
                ok = seq > lseq or (run is None and t > lt)  # no run id: lower seq + newer t = restart
            if not ok:
                self.rejected.add("seq")
                return None
        self._last[vid] = (run, seq, t)
        return st


def encode_command(cmd: Command) -> bytes:
    return msgpack.packb(cmd.to_map())


def decode_command(data: bytes, rej: Rejections) -> Command | None:
    """Validate an operator command; reasons are counted as "cmd_<reason>"."""
    m = _unpack(data, rej, "cmd_")
    if m is None:
        return None
    name, cid, t = m.get("cmd"), m.get("cid"), m.get("t")
    if name not in COMMANDS or not isinstance(cid, str) or not cid or not _num(t):
        rej.add("cmd_field")
        return None
    if not math.isfinite(t):
        rej.add("cmd_non_finite")
        return None
    start_t = m.get("start_t")
    if start_t is not None or name == "start":
        if not _num(start_t):
            rej.add("cmd_field")
            return None
        if not math.isfinite(start_t):
            rej.add("cmd_non_finite")
            return None
        start_t = float(start_t)
    target = None
    if "target" in m or name == "goto":
        target = _vec(m, "target", P_MAX_M, rej, "cmd_")
        if target is False:
            return None
    duration = m.get("duration")
    if duration is not None:
        if not _num(duration):
            rej.add("cmd_field")
            return None
        if not (math.isfinite(duration) and 0 < duration < 1e4):
            rej.add("cmd_range")
            return None
        duration = float(duration)
    to = m.get("to")
    if to is not None:
        if not isinstance(to, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in to):
            rej.add("cmd_field")
            return None
        to = tuple(to)
    return Command(name, cid, float(t), start_t, target, duration, to)  # type: ignore[arg-type]


def encode_status(status: dict[str, Any]) -> bytes:
    m = dict(status)
    m["ver"] = VERSION
    return msgpack.packb(m)


def status_t(m: dict[str, Any]) -> float | None:
    """A status map's run time `t`, or None when it has none (a number, not a bool)."""
    t = m.get("t")
    return float(t) if _num(t) else None


def decode_status(data: bytes) -> dict[str, Any] | None:
    """The status map, or None when it is not a v1 status (tools only; never raises)."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return None
    if not isinstance(m, dict) or m.get("ver") != VERSION or not isinstance(m.get("id"), int):
        return None
    return m


def command_from_map(m: dict[str, Any]) -> Command | None:
    """Rebuild a command carried inside a status (`last_cmd`)."""
    return decode_command(msgpack.packb(m), Rejections())
