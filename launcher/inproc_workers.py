"""The lockstep fleet split over K workers (`formation launch --inproc --workers K`).

Each worker owns a contiguous block of vehicle ids (balanced by cost: a simulated vehicle counts 1, a virtual
leader, which has no simulator, much less) with their `SimAutopilot`s, `Agent`s, memory MAVLink pipes and a
local `MemoryHub`. The coordinator (`WorkerFleet`) keeps the run clock, the Sequencer, the recorder and the
snapshot, and runs worker 0 itself (on two cores, K = 2 is then one busy process per core and one pipe round
trip per tick); workers 1..K-1 are child processes. Per control tick there is one round trip per child: the
coordinator sends "advance to t" with the states that other workers' vehicles published in the previous round
(only those a local vehicle subscribes to) and any operator commands; the worker does exactly what
`InProcFleet.advance` does for its vehicles (sims to t, then agents tick at t) and returns what its vehicles
published, as a small list of (key, bytes). Each side polls its pipe for a few ms (SPIN_S, yielding the CPU
between polls) before blocking on it: waking a blocked process on an idle virtual CPU can cost more than a
round of 16 vehicles' work.

The one difference from one process: a state crosses workers one round late. Inside a worker (and with
K = 1) a state is in its children's inboxes as soon as it is published, so a child that ticks after its
parent in the same round uses it at once; a child in another worker gets it before its next tick, i.e. up to
one control period later (stamped with the time it was published, as the memory hub would have stamped it).
The controller sees that as one period of extra transport delay on those edges, which is well within what the
real network adds; the results differ from K = 1 by millimetres, not in kind.

Deterministic: the workers' inputs are a pure function of the previous round's outputs, merged in worker
order (= vehicle order, since the blocks are contiguous), so the same scenario and K give identical runs,
whichever process runs worker 0 (`local=False` puts it in a child too).

Workers are daemon processes forked from this one (they inherit the compiled simulator kernel); each exits
when its pipe reaches EOF (coordinator closed or died), on `close()`, and, on Linux, when the coordinator dies
(PR_SET_PDEATHSIG). They ignore SIGINT: Ctrl-C is the coordinator's to handle (land, then stop).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from pathlib import Path

from agent import wire
from agent.bus import MemoryHub, vid_from_key
from agent.clock import ManualClock
from agent.loop import Agent
from agent.scenario import Scenario
from launcher.inproc import T0_S, LockstepIO, add_vehicle
from launcher.sequence import RunAborted
from launcher.supervise import set_parent_death_signal
from sim import kernel
from sim.autopilot import SimAutopilot

VIRTUAL_COST = 0.2  # a virtual leader's tick against a simulated vehicle's (sim + agent): no physics, no MAVLink
CLOSE_TIMEOUT_S = 2.0
# Before blocking on its pipe, a side polls it this long: the other side answers within a round (~1-5 ms) and a
# blocked process on an idle (virtual) CPU takes far longer than a poll to be woken up again.
SPIN_S = 0.003


def _recv(conn, spin_s: float = SPIN_S):
    if spin_s > 0.0 and not conn.poll(0):
        end = time.perf_counter() + spin_s
        # Yield while polling: on a busy machine (another process on a core) the one we wait for may be queued
        # on this very core, and a plain spin would hold it off for the whole spin.
        while not conn.poll(0) and time.perf_counter() < end:
            os.sched_yield()
    return conn.recv()


def partition(sc: Scenario, k: int) -> list[list[int]]:
    """K contiguous blocks of vehicle ids (scenario order), balanced by cost. Contiguous because parents tend to
    have nearby ids (bench.scenario_gen: i - 1, i - 2, i // 2), so most edges stay inside a worker."""
    vs = list(sc.vehicles)
    k = max(1, min(k, len(vs)))
    cost = [VIRTUAL_COST if v.role == "virtual" else 1.0 for v in vs]
    total = sum(cost)
    blocks: list[list[int]] = []
    acc, i = 0.0, 0
    for b in range(k):
        target = total * (b + 1) / k
        block = []
        # Take vehicles while it brings the running cost closer to this block's target, leaving at least one
        # vehicle for every block still to come.
        while i < len(vs) and len(vs) - i > k - b - 1:
            if block and abs(acc + cost[i] - target) > abs(acc - target) and b < k - 1:
                break
            block.append(vs[i].id)
            acc += cost[i]
            i += 1
        blocks.append(block)
    blocks[-1] += [v.id for v in vs[i:]]
    return blocks


class _Shard:
    """One worker's vehicles, as InProcFleet builds them, on a local hub. Remote parents of local vehicles get
    a placeholder bus on the local hub (created in scenario order, as with K = 1), so liveliness and clock pings
    behave as in one process; their states are injected with `MemoryHub.put_state`."""

    def __init__(self, sc: Scenario, scenario_file: Path, vids: list[int], t0: float, frameless: bool = True):
        local = set(vids)
        remote_parents = {e.parent for v in vids for e in sc.parents(v)} - local
        self.clock = ManualClock(t0)
        self.hub = MemoryHub(sc.fleet, self.clock)
        self.out: list[tuple[str, bytes]] = []
        self.hub.taps.append(lambda key, data: self.out.append((key, data)))
        self.sims: list[SimAutopilot] = []
        self.agents: list[Agent] = []
        for v in sc.vehicles:
            if v.id in remote_parents:
                self.hub.bus(v.id, ())
            if v.id in local:
                add_vehicle(sc, scenario_file, v, self.hub, self.clock, self.sims, self.agents, frameless)

    def round(self, states, commands, pending_end, t):
        """States from other workers (published at the previous tick: the clock still reads that tick), the
        operator's commands, the sims' catch-up to the end of the previous `advance` (as InProcFleet does it),
        then the tick at t. Returns (what the vehicles published, the first vehicle with a non-finite command, the
        round's wall seconds: the coordinator sums them per worker, to show how evenly the work is split)."""
        t0 = time.perf_counter()
        hub = self.hub
        for src, data in states:
            hub.put_state(src, data)
        for data in commands:
            hub.publish_command(data)
        if pending_end is not None:
            for s in self.sims:
                s.advance(pending_end)
            self.clock.set(pending_end)
        for s in self.sims:
            s.advance(t)
        self.clock.set(t)
        for a in self.agents:
            a.tick(t)
        out, self.out = self.out, []
        return out, _first_non_finite(self.agents), time.perf_counter() - t0

    def close(self) -> None:
        for a in self.agents:
            a.bus.close()


def _first_non_finite(agents) -> int | None:
    for a in agents:
        c = a.last_command
        if c is not None and not all(math.isfinite(x) for x in c.accel):
            return a.vid
    return None


def _worker_main(conn, others, sc, scenario_file, vids, t0, backend, ppid, frameless) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    set_parent_death_signal(signal.SIGKILL)  # when the coordinator dies, even by SIGKILL (pipe EOF covers the rest)
    if os.getppid() != ppid:  # the coordinator died before PDEATHSIG was set
        return
    for c in others:  # inherited ends of the coordinator: close them so that EOF means what it says
        c.close()
    if backend != kernel.BACKEND:  # a spawned (not forked) worker: the same kernel as the coordinator
        from sim import kernel_aot

        kernel_aot.use(backend)
    try:
        shard = _Shard(sc, scenario_file, vids, t0, frameless)
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        return
    conn.send(("ok",))
    while True:
        try:
            msg = _recv(conn)
        except (EOFError, OSError):
            return
        if msg is None:
            shard.close()
            return
        try:
            reply = shard.round(*msg)
        except Exception as exc:
            reply = ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc())
        try:
            conn.send(reply)
        except OSError:  # the coordinator is gone: so are we, quietly
            return
        if reply[0] == "error":
            return


class WorkerFleet(LockstepIO):
    """FleetIO for the lockstep mode over K worker processes (see the module docstring)."""

    def __init__(self, sc: Scenario, scenario_file: Path, recorder=None, workers: int = 2, local: bool = True,
                 frameless: bool = True):
        self.sc = sc
        self.clock = ManualClock(T0_S)
        self.epoch = T0_S
        self.recorder = recorder
        self.statuses: dict[int, dict] = {}
        self.states: dict[int, dict] = {}
        self._state_bytes: dict[int, bytes] = {}
        self.period_s = 1.0 / sc.control.rate_hz
        self.next_tick_t = T0_S
        self.blocks = partition(sc, workers)
        self.workers = len(self.blocks)
        # Where each vehicle's states must go besides its own worker: the workers of its remote children.
        needs = [{e.parent for v in block for e in sc.parents(v)} - set(block) for block in self.blocks]
        self._dest = {v.id: [w for w in range(self.workers) if v.id in needs[w]] for v in sc.vehicles}
        self._keys: dict[str, tuple[int | None, bool]] = {}  # key -> (vid, is a state): parsed once
        self._inbound: list[list[tuple[int, bytes]]] = [[] for _ in self.blocks]
        self._commands: list[bytes] = []
        self._pending_end: float | None = None
        self._bad: list[int | None] = [None] * len(self.blocks)  # per worker, as of its last round
        self._dead: str | None = None
        # Balance, for bench.inproc: each worker's summed round seconds, and how long the coordinator waited for
        # the children after its own round (what the slowest child cost beyond it, plus the pipe).
        self.busy_s = [0.0] * self.workers
        self.wait_s = 0.0
        self.rounds = 0
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        # Worker 0 runs in this process when `local` (the default): with K = 2 on two cores that is one
        # process per core and one pipe round trip per tick instead of two, while the coordinator's own work
        # (taps, sequencer) is small. The others are child processes: conns / procs by worker index.
        self._local: _Shard | None = None
        self.conns: dict[int, object] = {}
        self.procs: dict[int, mp.process.BaseProcess] = {}
        try:
            for w, block in enumerate(self.blocks):
                if w == 0 and local:
                    continue
                ours, theirs = ctx.Pipe()
                p = ctx.Process(target=_worker_main, name=f"formation-inproc-worker-{w}", daemon=True,
                                args=(theirs, list(self.conns.values()) + [ours], sc, scenario_file, block, T0_S,
                                      kernel.BACKEND, os.getpid(), frameless))
                p.start()
                theirs.close()
                self.conns[w] = ours
                self.procs[w] = p
            if local:  # after the forks: the children need no copy of it
                self._local = _Shard(sc, scenario_file, self.blocks[0], T0_S, frameless)
            for w in self.conns:
                self._recv(w)  # "ok": every shard built (or a one-line error)
        except BaseException:
            self.close()
            raise
        if self._dead is not None:
            msg = self._dead
            self.close()
            raise RunAborted(msg)

    # ----------------------------------------------------------------------------------------- workers

    def _describe(self, w: int) -> str:
        b = self.blocks[w]
        return f"lockstep worker {w} (vehicle{'s' if len(b) > 1 else ''} " \
               f"{b[0]}{'-' + str(b[-1]) if len(b) > 1 else ''})"

    def _lost(self, w: int, why: str | None = None) -> None:
        if self._dead is not None:
            return
        p = self.procs[w]
        if why is None:
            p.join(0.5)
            code = p.exitcode
            why = ("exited" if code is None else f"killed by signal {-code}" if code < 0
                   else f"exited with code {code}")
        self._dead = f"{self._describe(w)} {why}"

    def _recv(self, w: int):
        try:
            reply = _recv(self.conns[w])
        except (EOFError, OSError):
            self._lost(w)
            return None
        if reply and reply[0] == "error":  # a bug in a worker, not bad input: keep its traceback on stderr
            print(reply[2], file=sys.stderr, end="")
            self._lost(w, f"failed: {reply[1]}")
            return None
        return reply

    def _round(self, t: float) -> None:
        commands, self._commands = self._commands, []
        pending, self._pending_end = self._pending_end, None
        inbound = self._inbound
        for w, conn in self.conns.items():  # the children first, so that they work while worker 0 does
            msg, inbound[w] = (inbound[w], commands, pending, t), []
            try:
                conn.send(msg)
            except (BrokenPipeError, OSError):
                self._lost(w)
                raise RunAborted(self._dead) from None
        replies = {}
        if self._local is not None:
            msg, inbound[0] = (inbound[0], commands, pending, t), []
            replies[0] = self._local.round(*msg)
        t_wait = time.perf_counter()
        for w in self.conns:
            replies[w] = self._recv(w)
        self.wait_s += time.perf_counter() - t_wait
        self.rounds += 1
        if self._dead is not None:
            raise RunAborted(self._dead)
        self.clock.set(t)
        keys, dest = self._keys, self._dest
        for w in range(self.workers):  # worker order = vehicle order: the recorder sees what K = 1 would
            out, self._bad[w], busy = replies[w]
            self.busy_s[w] += busy
            for key, data in out:
                kv = keys.get(key)
                if kv is None:
                    kv = keys[key] = (vid_from_key(key), key.endswith("/state"))
                vid, is_state = kv
                self._tap(key, vid, is_state, data)
                if is_state:
                    for w2 in dest[vid]:
                        inbound[w2].append((vid, data))

    def _tap(self, key: str, vid: int | None, is_state: bool, data: bytes) -> None:
        if self.recorder is not None:
            self.recorder.write(key, data, self.clock.now())
        if vid is None:
            return
        if is_state:
            self._state_bytes[vid] = data
        elif key.endswith("/status"):
            m = wire.decode_status(data)
            if m is not None:
                self.statuses[vid] = m

    def close(self) -> None:
        """Stop every worker and wait for it (terminate, then kill, the ones that do not stop)."""
        for conn in self.conns.values():
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        if self._local is not None:
            self._local.close()
            self._local = None
        for p in self.procs.values():
            p.join(CLOSE_TIMEOUT_S)
            if p.is_alive():
                p.terminate()
                p.join(CLOSE_TIMEOUT_S)
            if p.is_alive():
                p.kill()
                p.join()
        for conn in self.conns.values():
            conn.close()
        self.conns, self.procs = {}, {}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ FleetIO

    def advance(self, dt_s: float) -> None:
        if self._dead is not None:
            raise RunAborted(self._dead)
        end = self.clock.now() + dt_s
        while self.next_tick_t <= end + 1e-12:
            t = self.next_tick_t
            self._round(t)
            self.next_tick_t = t + self.period_s
        # The sims' catch-up to `end` goes with the next round (no round trip of its own): no agent ticks
        # in between, so nothing can observe the difference.
        self._pending_end = end
        self.clock.set(end)

    def _publish_command(self, data: bytes) -> None:
        self._commands.append(data)  # every worker's hub gets it with the next round, before its agents tick

    def problems(self) -> list[str]:
        if self._dead is None:
            for w, p in self.procs.items():
                if not p.is_alive():
                    self._lost(w)
                    break
        if self._dead is not None:
            return [self._dead]
        bad = [v for v in self._bad if v is not None]
        return [f"vehicle {bad[0]} computed a non-finite command"] if bad else []
