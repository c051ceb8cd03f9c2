"""`formation launch --inproc`: every agent and every simulated vehicle in this one process, in lockstep.

The same `agent.loop.Agent` (controller, neighbour table, phases, MAVLink link) and the same
`sim.autopilot.SimAutopilot` (physics, PX4-like flight control and MAVLink handling) as the multi-process
run; only the transports differ: MAVLink bytes go through in-memory datagram pipes, Zenoh through
`agent.bus.MemoryHub`, and one manual clock is stepped: physics up to the next control instant, then every
agent ticks once at that instant. Deterministic, and far faster than real time.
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


class InProcFleet:
    """FleetIO for the lockstep mode. `advance` steps the whole fleet; `snapshot` reads the memory hub."""

    def __init__(self, sc: Scenario, scenario_file: Path, recorder=None):
        self.sc = sc
        self.clock = ManualClock(T0_S)
        self.epoch = T0_S
        self.hub = MemoryHub(sc.fleet, self.clock)
        self.statuses: dict[int, dict] = {}
        self.states: dict[int, dict] = {}
        self._state_bytes: dict[int, bytes] = {}
        self.recorder = recorder
        self.hub.taps.append(self._tap)
        self.sims: list[SimAutopilot] = []
        self.agents: list[Agent] = []
        for v in sc.vehicles:
            link = None
            if v.role != "virtual":
                sim_end, agent_end = MemoryTransport.pair()
                self.sims.append(SimAutopilot(load_sim_config(scenario_file, v.id), sim_end, self.clock))
                link = MavlinkLink(agent_end, self.clock, sysid=v.id, **link_frame_options(sc, v.id))
            bus = self.hub.bus(v.id, [e.parent for e in sc.parents(v.id)])
            self.agents.append(Agent(sc, v.id, bus, self.clock, link, late_join=False))
        self.period_s = 1.0 / sc.control.rate_hz
        self.next_tick_t = T0_S

    def _tap(self, key: str, data: bytes) -> None:
        now = self.clock.now()
        if self.recorder is not None:
            self.recorder.write(key, data, now)
        vid = vid_from_key(key)
        if vid is None:
            return
        if key.endswith("/status"):
            m = wire.decode_status(data)
            if m is not None:
                self.statuses[vid] = m
        elif key.endswith("/state"):
            self._state_bytes[vid] = data  # decoded when someone looks (snapshot), not 50-100 times a second

    # FleetIO
    def now(self) -> float:
        return self.clock.now()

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
        self.hub.publish_command(data)

    def problems(self) -> list[str]:
        bad = [a.vid for a in self.agents if a.last_command is not None
               and not all(math.isfinite(x) for x in a.last_command.accel)]
        return [f"vehicle {bad[0]} computed a non-finite command"] if bad else []


def run_inproc(sc: Scenario, out: Path, opts, view) -> Timeline:
    from launcher.recorder import InProcessRecorder

    with InProcessRecorder(out / "log.mcap", out / "scenario.toml") as rec:
        fleet = InProcFleet(sc, out / "scenario.toml", rec)
        seq = Sequencer(sc, fleet, on_tick=view.update_fn(fleet), poll_s=0.1)
        timeline = seq.run()
        for a in fleet.agents:
            a.bus.close()
    return timeline
