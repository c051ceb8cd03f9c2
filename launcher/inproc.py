"""`formation launch --inproc`: every agent and every simulated vehicle in this one process, in lockstep.

The same `agent.loop.Agent` (controller, neighbour table, phases, MAVLink link) and the same
`sim.autopilot.SimAutopilot` (physics, PX4-like flight control and MAVLink handling) as the multi-process
run; only the transports differ: MAVLink goes through in-memory pipes, Zenoh through `agent.bus.MemoryHub`, and
one manual clock is stepped: physics up to the next control instant, then every agent ticks once at that instant.
Deterministic, and far faster than real time.

The pipes are frameless (sim/transport.py): the telemetry streams and the setpoints cross as their packed
payloads, without the header, zero truncation and CRC that guard a real link and in one process guard against
nothing (without them the lockstep runs 1.12-1.18x faster: docs/PERFORMANCE.md). Each side still packs and unpacks
MAVLink's wire encoding with its own codec, and everything else (heartbeats, commands, acks) is framed as on a
socket. `frameless=False` frames everything, as over UDP: the same flight to the bit (tests/test_inproc_workers.py).

`--workers K` (K > 1) splits the vehicles over K processes in the same lockstep: launcher/inproc_workers.py
(states cross workers one control period late). K = 1 is this module's single-process fleet, unchanged.
"""

from __future__ import annotations

import math
from pathlib import Path

import msgpack

from agent import wire
from agent.bus import MemoryHub, vid_from_key
from agent.clock import ManualClock
from agent.loop import Agent
from agent.mavlink_link import MavlinkLink, link_frame_options
from agent.scenario import Scenario
from launcher.sequence import Sequencer, Timeline
from sim.autopilot import SimAutopilot
from sim.config import load_sim_config
from sim.transport import MemoryTransport

T0_S = 1000.0  # the lockstep run clock starts here (any value; not 0, so no "unset" look-alike)


def add_vehicle(sc: Scenario, scenario_file: Path, v, hub: MemoryHub, clock, sims: list, agents: list,
                frameless: bool = True) -> None:
    """One vehicle of a lockstep fleet: its sim (none for a virtual leader) and agent over a memory pipe
    (frameless: see the module's docstring)."""
    link = None
    if v.role != "virtual":
        sim_end, agent_end = MemoryTransport.pair(frameless)
        sims.append(SimAutopilot(load_sim_config(scenario_file, v.id), sim_end, clock))
        link = MavlinkLink(agent_end, clock, sysid=v.id, **link_frame_options(sc, v.id))
    bus = hub.bus(v.id, [e.parent for e in sc.parents(v.id)])
    agents.append(Agent(sc, v.id, bus, clock, link, late_join=False))


class LockstepIO:
    """The FleetIO both lockstep fleets share (this process alone, or K workers): the run clock, the snapshot of
    what the taps saw, commands. Subclasses set clock, sc, recorder, statuses, states, _state_bytes."""

    def now(self) -> float:
        return self.clock.now()

    def snapshot(self):
        for vid, data in self._state_bytes.items():
            self.states[vid] = msgpack.unpackb(data)
        self._state_bytes.clear()
        return dict(self.statuses), dict(self.states)

    def send(self, cmd: str, **fields):
        c = wire.Command(cmd, f"{cmd}-{len(self.statuses)}-{self.clock.now():.3f}", self.clock.now(), **fields)
        self.resend(c)
        return c

    def resend(self, command) -> None:
        data = wire.encode_command(command)
        if self.recorder is not None:
            self.recorder.write(f"formation/{self.sc.fleet}/cmd", data, self.clock.now())
        self._publish_command(data)


class InProcFleet(LockstepIO):
    """FleetIO for the lockstep mode. `advance` steps the whole fleet; `snapshot` reads the memory hub."""

    def __init__(self, sc: Scenario, scenario_file: Path, recorder=None, frameless: bool = True):
        self.sc = sc
        self.clock = ManualClock(T0_S)
        self.epoch = T0_S
        self.hub = MemoryHub(sc.fleet, self.clock)
        self.statuses: dict[int, dict] = {}
        self.states: dict[int, dict] = {}
        self._state_bytes: dict[int, bytes] = {}
        self._keys: dict[str, tuple[int | None, bool, bool]] = {}  # key -> (vid, is a state, is a status)
        self.recorder = recorder
        self.hub.taps.append(self._tap)
        self.sims: list[SimAutopilot] = []
        self.agents: list[Agent] = []
        for v in sc.vehicles:
            add_vehicle(sc, scenario_file, v, self.hub, self.clock, self.sims, self.agents, frameless)
        self.period_s = 1.0 / sc.control.rate_hz
        self.next_tick_t = T0_S

    def _tap(self, key: str, data: bytes) -> None:
        if self.recorder is not None:
            self.recorder.write(key, data, self.clock.now())
        kv = self._keys.get(key)
        if kv is None:  # a handful of keys, each put 50-100 times a second: parsed once
            kv = self._keys[key] = (vid_from_key(key), key.endswith("/state"), key.endswith("/status"))
        vid, is_state, is_status = kv
        if vid is None:
            return
        if is_state:
            self._state_bytes[vid] = data  # decoded when someone looks (snapshot), not 50-100 times a second
        elif is_status:
            m = wire.decode_status(data)
            if m is not None:
                self.statuses[vid] = m

    # FleetIO

    def advance(self, dt_s: float) -> None:
        end = self.clock.now() + dt_s
        while self.next_tick_t <= end + 1e-12:
            t = self.next_tick_t
            for s in self.sims:
                s.advance(t)
            self.clock.set(t)
            for a in self.agents:
                a.tick(t)
            self.next_tick_t = t + self.period_s
        for s in self.sims:
            s.advance(end)
        self.clock.set(end)

    def _publish_command(self, data: bytes) -> None:
        self.hub.publish_command(data)

    def problems(self) -> list[str]:
        bad = [a.vid for a in self.agents if a.last_command is not None
               and not all(math.isfinite(x) for x in a.last_command.accel)]
        return [f"vehicle {bad[0]} computed a non-finite command"] if bad else []

    def close(self) -> None:
        for a in self.agents:
            a.bus.close()


def make_fleet(sc: Scenario, scenario_file: Path, recorder=None, workers: int = 1, frameless: bool = True):
    """The lockstep FleetIO: this process alone for workers = 1 (the original path), else K worker processes.
    frameless: the MAVLink pipes' kind (module docstring). The caller closes it (`fleet.close()`), which for
    workers > 1 also waits for the processes to exit."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1:
        return InProcFleet(sc, scenario_file, recorder, frameless)
    from launcher.inproc_workers import WorkerFleet

    return WorkerFleet(sc, scenario_file, recorder, workers, frameless=frameless)


def run_inproc(sc: Scenario, out: Path, opts, view) -> Timeline:
    from launcher.recorder import InProcessRecorder

    with InProcessRecorder(out / "log.mcap", out / "scenario.toml") as rec:
        fleet = make_fleet(sc, out / "scenario.toml", rec, opts.workers)
        try:
            seq = Sequencer(sc, fleet, on_tick=view.update_fn(fleet), poll_s=0.1)
            timeline = seq.run()
        finally:
            fleet.close()  # workers > 1: no process outlives the run, whatever ended it
    return timeline
