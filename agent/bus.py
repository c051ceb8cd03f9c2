"""The agent's view of the network: a small `Bus` interface, a Zenoh implementation and an in-memory one.

Keys (DESIGN.md): `formation/<fleet>/vehicle/<id>/state` | `/status` | `/alive` (liveliness token),
`formation/<fleet>/cmd`, and `formation/<fleet>/vehicle/<id>/lastcmd`, a queryable through which every
agent serves the last operator command it acts on, so that an agent started late can join the phase the
fleet is in (it queries `formation/<fleet>/vehicle/*/lastcmd` at start and adopts the newest answer).
`formation/<fleet>/vehicle/<id>/clock` is a queryable that answers the agent's run clock
(`{"ver": 1, "id": int, "t": float}`): children ping their parents' clocks NTP-style (agent.clock
.OffsetEstimator); the reply is timestamped on Zenoh's network thread as it arrives.

QoS. State: congestion DROP (a late sample is worthless: latest-value semantics; the subscriber side keeps
a bounded deque), express (no batching), priority REAL_TIME (above everything else). Status: DROP, priority
DATA (it is repeated every 0.5 s, so a dropped one is repaired by the next); the status that answers a command
or announces a new phase ("urgent") leaves at once through a second publisher on the same key, express at
INTERACTIVE_HIGH (the commands' priority), still DROP. Never BLOCK from the control loop: with BLOCK, a slow
consumer anywhere downstream (an operator starved of CPU, 48 vehicles on 2 cores) filled the router's queues and
then every agent's, and the agents stopped in their status put for 10 s and more. Commands
(agent.command): RELIABLE + BLOCK, priority INTERACTIVE_HIGH, acknowledged through the status. Logs and
bulk traffic of other tools should stay at DATA_LOW or BACKGROUND.

A vehicle hears its neighbourhood, not the fleet: it subscribes only to its parents' state keys and
liveliness tokens (plus the command key). Parents' states from other processes wait in a ring per parent (Zenoh
keeps the newest STATE_RING). How they leave it is the scenario's `[comms] state_intake`:
- "arrival" (the default): a pump thread per parent takes each sample as it comes and stamps it then, so a state's
  age (receive time minus the sender's t) is the transport's delay;
- "tick": the control loop empties the rings itself at each tick, stamped with the tick's time. No pump threads
  and no thread wake-up per sample (about 0.5 % of a core less for 3 parents at 50 Hz, docs/PERFORMANCE.md), but
  the age then includes the wait for the tick (up to a control period). The controller uses the same samples
  either way: the newest at the tick.
A parent's state in this process, on this session (several agents in one process), comes through a callback that
its own put runs. The other callbacks never block. All append (receive time, bytes) to bounded deques
(latest-value semantics; the oldest falls off) that the control loop drains each tick.
"""

from __future__ import annotations

import glob
import itertools
import json
import math
import os
import re
import socket
import threading
from collections import deque
from collections.abc import Callable, Iterable
from typing import Protocol

import msgpack

from agent.clock import Clock
from agent.scenario import LOCAL_SOCKET_DIR, SESSION_PLACEHOLDER, STATE_INTAKES, unix_socket_path

INBOX = 8  # samples kept per parent between two ticks: only the newest valid one is used
STATE_RING = 4  # samples Zenoh holds per parent until they are taken (pump or tick); the oldest falls off
CMD_INBOX = 64


def state_key(fleet: str, vid: int | str) -> str:
    return f"formation/{fleet}/vehicle/{vid}/state"


def status_key(fleet: str, vid: int | str) -> str:
    return f"formation/{fleet}/vehicle/{vid}/status"


def alive_key(fleet: str, vid: int | str) -> str:
    return f"formation/{fleet}/vehicle/{vid}/alive"


def lastcmd_key(fleet: str, vid: int | str) -> str:
    return f"formation/{fleet}/vehicle/{vid}/lastcmd"


def clock_key(fleet: str, vid: int | str) -> str:
    return f"formation/{fleet}/vehicle/{vid}/clock"


STATE_QOS = {"congestion": "DROP", "express": True, "priority": "REAL_TIME"}
STATUS_QOS = {"congestion": "DROP", "express": False, "priority": "DATA"}
URGENT_STATUS_QOS = {"congestion": "DROP", "express": True, "priority": "INTERACTIVE_HIGH"}
CLOCK_PING_TIMEOUT_S = 0.5


def cmd_key(fleet: str) -> str:
    return f"formation/{fleet}/cmd"


def vid_from_key(key: str) -> int | None:
    """formation/<fleet>/vehicle/<id>/... -> id (None if not a vehicle key)."""
    parts = key.split("/")
    try:
        return int(parts[parts.index("vehicle") + 1])
    except (ValueError, IndexError):
        return None


def _clock_reply(vid: int, t: float) -> bytes:
    return msgpack.packb({"ver": 1, "id": vid, "t": t})


def decode_clock_reply(data: bytes, vid: int) -> float | None:
    """The remote run time in a clock reply from vehicle `vid`, or None (never raises)."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return None
    if not isinstance(m, dict) or m.get("ver") != 1 or m.get("id") != vid:
        return None
    t = m.get("t")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        return None
    return float(t)


def _drain(q: deque) -> list:
    """Everything in q, oldest first. Safe against a Zenoh thread appending meanwhile: popleft is atomic, and the
    control loop is a deque's only consumer, so what `while q` saw is still there to pop. Most of these deques are
    empty at most ticks, and asking is cheaper than ending on IndexError: after a tick's sleep, six empty drains
    took ~29 us of CPU asked and ~53 us raised (docs/PERFORMANCE-HISTORY.md, the thirteenth pass)."""
    out = []
    while q:
        out.append(q.popleft())
    return out


class Bus(Protocol):
    """What an agent needs from the network. Every method is non-blocking."""

    def publish_state(self, data: bytes) -> None: ...

    def publish_status(self, data: bytes, urgent: bool = False) -> None:
        """urgent: the status answers a command or announces a phase (sent at once, at a higher priority)."""
        ...

    def drain_states(self) -> list[tuple[int, float, bytes]]:
        """(parent id, receive run time, payload) received since the last call, oldest first."""
        ...

    def drain_liveliness(self) -> list[tuple[int, bool]]:
        """(parent id, alive) token events since the last call."""
        ...

    def drain_commands(self) -> list[bytes]: ...

    def set_last_command(self, data: bytes | None) -> None:
        """What this agent's lastcmd queryable answers from now on."""
        ...

    def request_last_commands(self) -> None:
        """Ask the fleet for its last commands; answers arrive through `drain_last_commands`."""
        ...

    def drain_last_commands(self) -> tuple[list[bytes], bool]:
        """(answers so far, finished) of the last request."""
        ...

    def ping_clocks(self) -> None:
        """Ask every parent's clock queryable for its time (answers via `drain_clock_replies`)."""
        ...

    def drain_clock_replies(self) -> list[tuple[int, float, bytes, float]]:
        """(parent id, our time when asked, its reply payload, our time when the reply arrived)."""
        ...

    def close(self) -> None: ...


# ------------------------------------------------------------------------------------------------- Zenoh


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error as one readable line: a JSON5 error's own message, without the Rust source locations that
    zenoh appends (`... at /root/.cargo/git/checkouts/zenoh-.../endpoint.rs:615.`)."""
    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else type(exc).__name__
    inner = re.search(r'msg: "(.*?)", location', text)  # `JSON error: Message { msg: "...", location: ... }`
    if inner:
        text = inner.group(1)
    return re.sub(r" at /\S+\.rs:\d+\.?", "", text).strip() or type(exc).__name__


# Zenoh's five runtimes (app, acc, tx, rx with 2 workers, net) handed over to net's one worker: the ZENOH_RUNTIME for
# a process with one agent (its few links need no more threads). A state received then wakes one Zenoh thread,
# not two. The onboard unit sets it (deploy/formation-agent@.service), and `formation launch` gives it to each
# agent process of one vehicle unless ZENOH_RUNTIME is set already: at 16 @ 100 Hz with a sim each, 0.1-2.1 points
# less per agent in 6 alternated rounds, the state age's tails no longer (docs/PERFORMANCE.md, eighteenth pass).
# Several agents in one process keep Zenoh's defaults: their session carries all of them (thirteenth pass: 128
# against 120 % at 4 per process).
# The launcher's own router on the vehicles' machine gets it too, with two workers above 32 agent processes
# (launcher.launch.router_environment).
ONE_AGENT_ZENOH_RUNTIME = "(app: (handover: net), acc: (handover: net), tx: (handover: net), rx: (handover: net))"


_configs_built = itertools.count()


def listen_endpoints(listen) -> list[str]:
    """The endpoints a session listens on: SESSION_PLACEHOLDER made unique to this session, and the directory of a
    Unix socket created (owner only) if missing. Zenoh removes its socket at close and takes over a stale one."""
    session = f"{os.getpid()}-{next(_configs_built)}"
    out = []
    for ep in listen:
        ep = ep.replace(SESSION_PLACEHOLDER, session)
        path = unix_socket_path(ep)
        if path:
            os.makedirs(os.path.dirname(path) or ".", mode=0o700, exist_ok=True)
        out.append(ep)
    return out


def _running(pid: int) -> bool:
    """A process of this pid exists and is not a zombie (a killed child not yet reaped has closed its sockets)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rpartition(b")")[2].split()[0] not in (b"Z", b"X")
    except (OSError, IndexError):
        return False


def sweep_stale_sockets(folder: str = LOCAL_SOCKET_DIR) -> int:
    """Remove the sockets (and Zenoh's lock files beside them) in folder whose process, the pid in the name that
    listen_endpoints gave it, is gone and that nobody listens on any more: what a session killed with SIGKILL left
    behind (Zenoh would take a stale one over, but they would pile up). A socket that still accepts (a process in
    another pid namespace) stays. Returns how many files went."""
    gone = 0
    for path in glob.glob(os.path.join(glob.escape(folder), "*-*.sock")):
        pid = os.path.basename(path).split("-", 1)[0]
        if not pid.isdigit() or _running(int(pid)):
            continue
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.settimeout(0.2)
            probe.connect(path)
            continue  # it accepts: alive, somewhere
        except ConnectionRefusedError:
            pass
        except OSError:
            continue
        finally:
            probe.close()
        for stale in (path, path + ".lock"):
            try:
                os.unlink(stale)
                gone += 1
            except FileNotFoundError:
                pass
    return gone


def zenoh_config(network=None, config_file: str | None = None):
    """A zenoh.Config: the `--zenoh` JSON5 file as is, else the scenario's [network] section (or its safe
    defaults: peer, listen tcp/127.0.0.1:0, multicast scouting on "lo"). Never the library's stock config,
    which listens on every interface."""
    import zenoh

    if config_file:
        return zenoh.Config.from_file(config_file)
    if network is None:
        from agent.scenario import Network

        network = Network()
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(network.mode))
    c.insert_json5("listen/endpoints", json.dumps(listen_endpoints(network.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(network.connect)))
    c.insert_json5("scouting/multicast/enabled", "true" if network.multicast else "false")
    # Zenoh's shared-memory transport off. Its default puts every put, query or reply above 3 KB through a 16 MiB
    # pool mapped into the sender (+26 MB of RSS: bench.scale's agents at 48 vehicles, whose probe statuses grow
    # that large), with two watchdog threads, and leaves its /dev/shm files behind even after a clean close. Our
    # messages are a few hundred bytes, and SHM only serves sessions on one host anyway.
    c.insert_json5("transport/shared_memory/enabled", "false")
    if network.multicast:
        c.insert_json5("scouting/multicast/interface", json.dumps(network.multicast_interface))
    lease_ms = getattr(network, "lease_ms", None)
    if lease_ms is not None:  # how fast a silent (frozen, out of range) session is declared gone
        c.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
        c.insert_json5("transport/link/tx/keep_alive", json.dumps(int(network.keep_alive)))
    retry_ms = getattr(network, "connect_retry_ms", None)
    if retry_ms is not None and network.connect:  # how soon a lost router / peer is dialled again
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": int(retry_ms),
                                                    "period_max_ms": int(max(retry_ms, 1000)),
                                                    "period_increase_factor": 1.5}))
    return c


class ZenohBus:
    """The Bus on an open zenoh.Session (the caller owns the session: `with zenoh.open(cfg) as s:`)."""

    def __init__(self, session, fleet: str, vid: int, parents: Iterable[int], clock: Clock, *,
                 state_intake: str = "arrival"):
        import zenoh

        if state_intake not in STATE_INTAKES:
            raise ValueError(f"state_intake must be one of {', '.join(STATE_INTAKES)}, not {state_intake!r}")

        self._z = zenoh
        self.s = session
        self.fleet = fleet
        self.vid = vid
        self.clock = clock
        self.parents = tuple(parents)
        # One inbox per parent: a flood on one parent's key must not push the other parents' samples out.
        self._inboxes: dict[int, deque[tuple[int, float, bytes]]] = {p: deque(maxlen=INBOX) for p in self.parents}
        self._alive: deque[tuple[int, bool]] = deque(maxlen=256)
        self._cmds: deque[bytes] = deque(maxlen=CMD_INBOX)
        self._last_cmd: bytes | None = None
        self._query = None
        self._query_replies: list[bytes] = []
        self._query_done = True
        cc = zenoh.CongestionControl
        # State: DROP (a late sample is worthless; never stall the loop), express (no batching delay).
        self.pub_state = session.declare_publisher(state_key(fleet, vid), congestion_control=cc.DROP,
                                                   express=True, priority=zenoh.Priority.REAL_TIME)
        self.pub_status = session.declare_publisher(status_key(fleet, vid), congestion_control=cc.DROP,
                                                    express=False, priority=zenoh.Priority.DATA)
        self.pub_status_urgent = session.declare_publisher(
            status_key(fleet, vid), congestion_control=cc.DROP, express=True,
            priority=zenoh.Priority.INTERACTIVE_HIGH)
        self.subs = []
        self._pumps: list[threading.Thread] = []
        self._rings: list[tuple[int, object]] = []  # state_intake "tick": (parent, its ring), emptied by drain_states
        for p in self.parents:
            # A ring (the newest STATE_RING samples, in Rust), drained by a pump thread or at the tick, not a callback:
            # zenoh-python runs callbacks from an unbounded queue, and a consumer starved of CPU then reads samples
            # seconds old (measured: 2.9 s after 4 s of a 1 kHz stream into a 4 ms consumer; 8-14 ms through a ring of
            # 8).
            sub = session.declare_subscriber(state_key(fleet, p), zenoh.handlers.RingChannel(STATE_RING),
                                             allowed_origin=zenoh.Locality.REMOTE)
            self.subs.append(sub)
            # A parent in this process, on this session (formation-agent --id A --id B ...): its put runs this
            # callback on the spot, in its own tick, so a child ticking after it in the same round uses the new
            # state, not the one of the round before (through the ring, the pump would wake too late for that).
            self.subs.append(session.declare_subscriber(
                state_key(fleet, p), zenoh.handlers.Callback(self._local_state(p), indirect=False),
                allowed_origin=zenoh.Locality.SESSION_LOCAL))
            if state_intake == "tick":
                self._rings.append((p, sub.handler))
            else:
                self._pumps.append(threading.Thread(target=self._pump_states, args=(p, sub.handler), daemon=True,
                                                    name=f"state-{p}"))
            self.subs.append(session.liveliness().declare_subscriber(alive_key(fleet, p), self._on_alive,
                                                                     history=True))
        self.subs.append(session.declare_subscriber(cmd_key(fleet), self._on_cmd))
        self.queryable = session.declare_queryable(lastcmd_key(fleet, vid), self._on_query)
        self._clock_replies: deque[tuple[int, float, bytes, float]] = deque(maxlen=64)
        self.clock_queryable = session.declare_queryable(
            clock_key(fleet, vid), zenoh.handlers.Callback(self._on_clock_query, indirect=False))
        # Declared last: a session's declarations reach the others in order, so whoever sees this vehicle alive
        # also knows its queryables (a late joiner's lastcmd query sent on the token alone found none, once in CI).
        self.token = session.liveliness().declare_token(alive_key(fleet, vid))
        for t in self._pumps:
            t.start()

    def _pump_states(self, parent: int, ring) -> None:
        """One parent's state samples from its ring into its inbox, stamped with the time they reach Python."""
        states, now, closed = self._inboxes[parent], self.clock.now, self._z.ZError
        try:
            while True:
                sample = ring.recv()  # blocks without the GIL; raises once the subscriber is undeclared
                states.append((parent, now(), sample.payload.to_bytes()))
        except closed:
            return

    def _local_state(self, parent: int) -> Callable:
        states, now = self._inboxes[parent], self.clock.now

        def on_state(sample) -> None:  # the putting thread, inside its put: stamp and append, nothing more
            states.append((parent, now(), sample.payload.to_bytes()))

        return on_state

    # Callbacks run on Zenoh's threads: only take bytes and append (deque.append is atomic under the GIL).

    def _on_alive(self, sample) -> None:
        vid = vid_from_key(str(sample.key_expr))
        if vid is not None:
            self._alive.append((vid, sample.kind == self._z.SampleKind.PUT))

    def _on_cmd(self, sample) -> None:
        self._cmds.append(sample.payload.to_bytes())

    def _on_query(self, query) -> None:
        data = self._last_cmd
        if data is not None:
            query.reply(lastcmd_key(self.fleet, self.vid), data)

    def _on_clock_query(self, query) -> None:
        query.reply(clock_key(self.fleet, self.vid), _clock_reply(self.vid, self.clock.now()))

    def ping_clocks(self) -> None:
        z, clock, out = self._z, self.clock, self._clock_replies
        for p in self.parents:
            t0 = clock.now()

            def on_reply(reply, p=p, t0=t0) -> None:  # network thread: timestamp first, then append
                t2 = clock.now()
                ok = reply.ok
                if ok is not None:
                    out.append((p, t0, ok.payload.to_bytes(), t2))

            try:
                self.s.get(clock_key(self.fleet, p), z.handlers.Callback(on_reply, indirect=False),
                           timeout=CLOCK_PING_TIMEOUT_S)
            except Exception:  # a closing session: the next round tries again
                return

    def drain_clock_replies(self):
        return _drain(self._clock_replies)

    def publish_state(self, data: bytes) -> None:
        self.pub_state.put(data)

    def publish_status(self, data: bytes, urgent: bool = False) -> None:
        (self.pub_status_urgent if urgent else self.pub_status).put(data)

    @property
    def _states(self) -> list[tuple[int, float, bytes]]:
        """Every parent's pending samples (a snapshot; list(deque) copies atomically under the GIL)."""
        return [x for q in self._inboxes.values() for x in list(q)]

    def drain_states(self):
        out = []
        if self._rings:  # state_intake "tick": received now, as far as this agent can tell
            now = self.clock.now()
            for p, ring in self._rings:
                while (sample := ring.try_recv()) is not None:
                    out.append((p, now, sample.payload.to_bytes()))
        for q in self._inboxes.values():
            out += _drain(q)
        return out

    def drain_liveliness(self):
        return _drain(self._alive)

    def drain_commands(self):
        return _drain(self._cmds)

    def set_last_command(self, data: bytes | None) -> None:
        self._last_cmd = data

    def request_last_commands(self, timeout_s: float = 0.5) -> None:
        self._query_replies = []
        self._query_done = False
        self._query = self.s.get(f"formation/{self.fleet}/vehicle/*/lastcmd",
                                 self._z.handlers.FifoChannel(64), timeout=timeout_s)

    def drain_last_commands(self) -> tuple[list[bytes], bool]:
        if self._query is not None and not self._query_done:
            while True:
                try:
                    r = self._query.try_recv()
                except self._z.ZError:  # channel closed: the get has finished
                    self._query_done = True
                    self._query = None
                    break
                if r is None:
                    break
                if r.ok is not None and vid_from_key(str(r.ok.key_expr)) != self.vid:
                    self._query_replies.append(r.ok.payload.to_bytes())
        return list(self._query_replies), self._query_done

    def close(self) -> None:
        """Undeclare everything (the session itself is closed by its `with` block)."""
        for x in [*self.subs, self.queryable, self.clock_queryable, self.token, self.pub_state, self.pub_status,
                  self.pub_status_urgent]:
            try:
                x.undeclare()
            except Exception:  # already closed with the session
                pass
        self.subs = []
        self._rings = []
        for t in self._pumps:  # their rings are closed now: each returns from recv() at once
            t.join(timeout=1.0)


# ------------------------------------------------------------------------------------------------ memory


class MemoryHub:
    """An in-process stand-in for a Zenoh fleet: routes bytes between MemoryBus instances synchronously.

    `taps` see every state and status put (the launcher's recorder in `--inproc` mode):
    `hub.taps.append(lambda key, data: ...)`.
    """

    def __init__(self, fleet: str, clock: Clock):
        self.fleet = fleet
        self.clock = clock
        self.buses: dict[int, MemoryBus] = {}
        self.taps: list[Callable[[str, bytes], None]] = []
        self._children: dict[int, list[MemoryBus]] = {}  # state routing: src -> subscribed buses

    def bus(self, vid: int, parents: Iterable[int]) -> MemoryBus:
        b = MemoryBus(self, vid, tuple(parents))
        self._children.clear()
        for other in self.buses.values():  # others' parents that are this one see its token appear
            if vid in other.parents:
                other._alive.append((vid, True))
        self.buses[vid] = b
        for p in b.parents:  # liveliness history, as Zenoh's history=True gives
            if p in self.buses:
                b._alive.append((p, True))
        return b

    def publish_command(self, data: bytes) -> None:
        """What `formation cmd` does on a real network."""
        for b in self.buses.values():
            b._cmds.append(data)

    def _put(self, key: str, src: int, data: bytes) -> None:
        for tap in self.taps:
            tap(key, data)
        if key.endswith("/state"):
            self.put_state(src, data)

    def put_state(self, src: int, data: bytes) -> None:
        """A state from `src` to the buses that subscribe to it (its children), as Zenoh would deliver it."""
        children = self._children.get(src)
        if children is None:  # the routing table, rebuilt when a bus joins or leaves
            children = self._children[src] = [b for b in self.buses.values() if src in b.parents]
        now = self.clock.now()
        for b in children:
            b._states.append((src, now, data))

    def _leave(self, vid: int) -> None:
        self.buses.pop(vid, None)
        self._children.clear()
        for b in self.buses.values():
            if vid in b.parents:
                b._alive.append((vid, False))


class MemoryBus:
    """The Bus interface over a MemoryHub: same semantics as ZenohBus, delivery at once, no threads."""

    def __init__(self, hub: MemoryHub, vid: int, parents: tuple[int, ...]):
        self.hub = hub
        self.vid = vid
        self.parents = parents
        self.fleet = hub.fleet
        self._states: deque[tuple[int, float, bytes]] = deque(maxlen=INBOX * max(1, len(parents)))
        self._alive: deque[tuple[int, bool]] = deque(maxlen=256)
        self._cmds: deque[bytes] = deque(maxlen=CMD_INBOX)
        self._last_cmd: bytes | None = None
        self._replies: list[bytes] = []
        self._clock_replies: deque = deque(maxlen=64)
        self.closed = False
        self._state_key = state_key(self.fleet, vid)  # built once: a state is published every tick

    def publish_state(self, data: bytes) -> None:
        if not self.closed:
            self.hub._put(self._state_key, self.vid, data)

    def publish_status(self, data: bytes, urgent: bool = False) -> None:
        if not self.closed:
            self.hub._put(status_key(self.fleet, self.vid), self.vid, data)

    # No other thread appends here (delivery is synchronous), so a drain is a copy and a clear; and the inboxes
    # are empty in most ticks (liveliness, commands, clock replies), which this tells without raising IndexError.
    @staticmethod
    def _take(q: deque) -> list:
        if not q:
            return []
        out = list(q)
        q.clear()
        return out

    def drain_states(self):
        return self._take(self._states)

    def drain_liveliness(self):
        return self._take(self._alive)

    def drain_commands(self):
        return self._take(self._cmds)

    def set_last_command(self, data: bytes | None) -> None:
        self._last_cmd = data

    def request_last_commands(self, timeout_s: float = 0.5) -> None:
        self._replies = [b._last_cmd for b in self.hub.buses.values()
                         if b is not self and b._last_cmd is not None]

    def drain_last_commands(self) -> tuple[list[bytes], bool]:
        return list(self._replies), True

    def ping_clocks(self) -> None:
        now = self.hub.clock.now()  # one clock for the whole hub: offset 0, rtt 0
        for p in self.parents:
            if p in self.hub.buses:
                self._clock_replies.append((p, now, _clock_reply(p, now), now))

    def drain_clock_replies(self):
        return self._take(self._clock_replies)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.hub._leave(self.vid)
