"""Where one agent tick's CPU goes, section by section, in its formation phase (`bench.agent --sections`).

The agent's code is not changed: the methods below are wrapped, for one process, with a clock around each call,
and only the calls made inside vehicle `vid`'s formation-phase ticks are counted. The figures are us per tick
(calls per tick differ: a telemetry datagram does not come with every tick), and a section includes the sections it
calls. The clock is perf_counter (vDSO, ~0.1 us a read): a thread-CPU clock read is a system call of 1-3 us on this
VM, and some 40 of them per tick would be a third of a warm tick. So these are wall times; a tick is rarely
preempted on a machine this idle, and bench.agent's `flight` gives the main thread's CPU beside them.

Two ways to run it:
- in this process around a lockstep fleet (`installed(vid)`), as `bench.agent`'s `tick_cpu_us` back to back;
- around a real agent process: `python -m bench.tick_sections --out F.json --vid V -- <formation-agent args>`
  runs `agent.main` with the wrappers and writes the sections when it exits (SIGTERM included).
Side by side they show how much of each section a real-time tick pays for the caches it finds cold.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import time

from launcher.argtypes import at_least

# label -> (module, class or None for a module function, attribute)
SECTIONS = {
    "tick": ("agent.loop", "Agent", "tick"),
    "link.poll": ("agent.mavlink_link", "MavlinkLink", "poll"),
    "link.poll: transport recv (UDP)": ("agent.mavlink_transport", "UdpIn", "recv"),
    "link.poll: transport recv (memory)": ("sim.transport", "MemoryTransport", "recv"),
    "link.poll: frames split": ("agent.mavlink_codec", None, "split"),
    "link.poll: messages handled": ("agent.mavlink_link", "MavlinkLink", "_handle_fast"),
    "states: drained (Zenoh)": ("agent.bus", "ZenohBus", "drain_states"),
    "states: drained (memory)": ("agent.bus", "MemoryBus", "drain_states"),
    "states: decoded and checked": ("agent.neighbours", "NeighbourTable", "on_sample"),
    "clock sync": ("agent.loop", "Agent", "_clock_sync"),
    "controller (the control law)": ("agent.controller", "VehicleController", "update"),
    "setpoint sent": ("agent.mavlink_link", "MavlinkLink", "send_attitude"),
    "setpoint sent: transport send (UDP)": ("agent.mavlink_transport", "UdpIn", "send"),
    "setpoint sent: transport send (memory)": ("sim.transport", "MemoryTransport", "send"),
    "own state published": ("agent.loop", "Agent", "_publish_vehicle_state"),
    "status (2 Hz)": ("agent.loop", "Agent", "status"),
}


class _Timer:
    def __init__(self, vid: int):
        self.vid = vid
        self.on = False  # inside a measured tick
        self.ns = dict.fromkeys(SECTIONS, 0)
        self.calls = dict.fromkeys(SECTIONS, 0)
        self._undo: list[tuple[object, str, object]] = []

    def _wrap(self, label: str, fn):
        clock = time.perf_counter_ns
        if label == "tick":
            from agent.phases import Phase

            def tick(agent, *a, **kw):
                self.on = agent.vid == self.vid and agent.phase == Phase.FORMATION
                if not self.on:
                    return fn(agent, *a, **kw)
                t0 = clock()
                try:
                    return fn(agent, *a, **kw)
                finally:
                    self.ns[label] += clock() - t0
                    self.calls[label] += 1
                    self.on = False
            return tick

        def section(*a, **kw):
            if not self.on:
                return fn(*a, **kw)
            t0 = clock()
            try:
                return fn(*a, **kw)
            finally:
                self.ns[label] += clock() - t0
                self.calls[label] += 1
        return section

    def install(self) -> None:
        for label, (module, cls, attr) in SECTIONS.items():
            owner = importlib.import_module(module)
            if cls is not None:
                owner = getattr(owner, cls)
            fn = owner.__dict__[attr] if cls is not None else getattr(owner, attr)
            self._undo.append((owner, attr, fn))
            setattr(owner, attr, self._wrap(label, fn))

    def uninstall(self) -> None:
        for owner, attr, fn in reversed(self._undo):
            setattr(owner, attr, fn)
        self._undo.clear()

    def report(self) -> dict:
        ticks = self.calls["tick"]
        if not ticks:
            raise RuntimeError(f"vehicle {self.vid} never ticked in its formation phase")
        return {"ticks": ticks, "us_per_tick": {k: round(self.ns[k] / ticks / 1e3, 1)
                                                for k in SECTIONS if self.calls[k]}}


@contextlib.contextmanager
def installed(vid: int):
    """The wrappers on for vehicle vid's formation ticks in this process; yields the timer (`.report()`)."""
    timer = _Timer(vid)
    timer.install()
    try:
        yield timer
    finally:
        timer.uninstall()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("usage: python -m bench.tick_sections --out F.json --vid V -- <formation-agent args>", file=sys.stderr)
        return 2
    k = argv.index("--")
    ap = argparse.ArgumentParser(prog="python -m bench.tick_sections")
    ap.add_argument("--out", required=True)
    ap.add_argument("--vid", type=at_least(1), required=True)
    a = ap.parse_args(argv[:k])
    from agent.main import main as agent_main

    with installed(a.vid) as timer:
        rc = agent_main(argv[k + 1:])
        with open(a.out, "w") as f:
            json.dump(timer.report() if timer.calls["tick"] else {"ticks": 0, "us_per_tick": {}}, f)
    return rc


if __name__ == "__main__":
    sys.exit(main())
