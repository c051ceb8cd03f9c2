"""The flight of one run, the same for the multi-process and the lockstep in-process fleet:

    all agents ready -> takeoff -> all READY -> start (at an absolute time just ahead) -> duration -> land
    -> all LANDED

Every command is acknowledged: agents echo its id in their status; a command without every ack within
1 s (run clock, and at least 1 s of wall time when the run clock is faster) is sent again (same id, so agents
that already have it ignore the copy).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

from agent import wire
from agent.scenario import Scenario

ACK_TIMEOUT_S = 1.0
STALE_STATUS_S = 2.0  # a status older than this (run time): the vehicle is not heard from (4 periods of 0.5 s)
STALE_WAIT_MAX_S = 30.0  # how long acks are awaited while no silent vehicle is heard from (wall s at speed 1)
START_LEAD_S = 1.0  # the start time is this far ahead of now, so every agent has it before it applies


class RunAborted(RuntimeError):
    """A run that cannot go on (a process died, a phase never came); the message is one line."""


class StartRefused(RunAborted):
    """Every agent acked `start` but some refused it ("ignored: why"): the run cannot go on."""


class FleetIO(Protocol):
    """What the sequencer needs from a fleet, whatever runs it."""

    def now(self) -> float:
        """Run clock, s."""
        ...

    def advance(self, dt_s: float) -> None:
        """Let dt_s of run time pass (sleep in real time, or step the lockstep simulation)."""
        ...

    def snapshot(self) -> tuple[dict[int, dict], dict[int, dict]]:
        """(latest status by vehicle id, latest state by vehicle id)."""
        ...

    def send(self, cmd: str, **fields):
        """Broadcast a command; returns the wire.Command (with its cid)."""
        ...

    def resend(self, command) -> None: ...

    def problems(self) -> list[str]:
        """Anything that makes the run impossible (e.g. a child process exited)."""
        ...


@dataclass
class Timeline:
    """Run-clock times of the run's milestones (also written to the log by the commands themselves)."""

    takeoff_t: float | None = None
    start_t: float | None = None
    land_t: float | None = None
    landed_t: float | None = None
    events: list[str] = field(default_factory=list)


class Sequencer:
    def __init__(self, scenario: Scenario, fleet: FleetIO, on_tick: Callable[[str, Timeline], None] | None = None,
                 poll_s: float = 0.05):
        self.sc = scenario
        self.fleet = fleet
        self.ids = scenario.ids
        self.on_tick = on_tick or (lambda phase, tl: None)
        self.poll_s = poll_s
        self.timeline = Timeline()
        self.interrupted = False  # set from a signal handler: land now, then stop

    # ------------------------------------------------------------------------------------------ helpers

    def _check(self) -> None:
        problems = self.fleet.problems()
        if problems:
            raise RunAborted(problems[0])

    def wait_until(self, what: str, pred: Callable[[dict[int, dict]], bool], timeout_s: float,
                   interruptible: bool = True) -> None:
        deadline = self.fleet.now() + timeout_s
        while True:
            statuses, _ = self.fleet.snapshot()
            if pred(statuses):
                return
            self._check()
            if interruptible and self.interrupted:
                raise KeyboardInterrupt
            if self.fleet.now() > deadline:
                raise RunAborted(f"timed out after {timeout_s:g} s waiting for {what}" + self._who(statuses))
            self.on_tick(what, self.timeline)
            self.fleet.advance(self.poll_s)

    def _who(self, statuses: dict[int, dict]) -> str:
        parts = []
        for i in self.ids:
            st = statuses.get(i)
            parts.append(f"{i}: no status" if st is None else
                         f"{i}: {st.get('phase')}{' ' + str(st['failsafe']) if st.get('failsafe') else ''}")
        return " (" + ", ".join(parts) + ")"

    def command(self, cmd: str, targets: Iterable[int] | None = None, **fields):
        """Send and wait for every target's ack, resending each ACK_TIMEOUT_S; gives up after 5 tries (tries while
        no silent vehicle is heard from do not count, for up to STALE_WAIT_MAX_S)."""
        targets = list(self.ids if targets is None else targets)
        c = self.fleet.send(cmd, **fields)
        self.timeline.events.append(f"{self.fleet.now():.2f} {cmd}")
        # Acks cross a real network in wall time (TCP retransmissions on a lossy link take hundreds of ms): on a run
        # clock faster than real time each try still waits at least ACK_TIMEOUT_S of wall time.
        speed = getattr(getattr(self.fleet, "clock", None), "speed", 1.0)
        try_s = ACK_TIMEOUT_S * max(1.0, speed)
        give_up_t = self.fleet.now() + STALE_WAIT_MAX_S * max(1.0, speed)
        tries = 0
        while tries < 5:
            try:
                self.wait_until(f"acks of {cmd}", lambda s: all(s.get(i, {}).get("ack") == c.cid for i in targets),
                                try_s, interruptible=False)
                if cmd == "start":  # a refused start (e.g. clocks out of sync) must stop the run, loudly
                    statuses, _ = self.fleet.snapshot()
                    refused = [(i, str(statuses[i].get("ack_result", ""))) for i in targets
                               if str(statuses[i].get("ack_result", "ok")) != "ok"]
                    if refused:
                        raise StartRefused("start refused by " + "; ".join(f"vehicle {i}: {r}" for i, r in refused))
                return c
            except StartRefused:
                raise
            except RunAborted:
                self._check()
                # A try counts only if somebody who has not acked is still heard from. When every silent
                # vehicle's statuses have stopped (a saturated machine, a partitioned network: 48 vehicles on 2
                # cores went 5-15 s without a status getting through), nobody can tell whether the command
                # arrived: keep resending, up to STALE_WAIT_MAX_S.
                silent, ages = self._silent(c.cid, targets)
                all_stale = all(a is None or a > STALE_STATUS_S for a in ages)
                if not (silent and all_stale and self.fleet.now() < give_up_t):
                    tries += 1
                self.fleet.resend(c)
        silent, ages = self._silent(c.cid, targets)
        raise RunAborted(f"no ack of {cmd} from vehicle(s) {', '.join(map(str, silent))}"
                         + self._last_heard(ages))

    def _silent(self, cid: str, targets: list[int]) -> tuple[list[int], list[float | None]]:
        """The targets without an ack of cid, and how old each one's newest status is (None: no status)."""
        statuses, _ = self.fleet.snapshot()
        now = self.fleet.now()
        silent = [i for i in targets if statuses.get(i, {}).get("ack") != cid]
        ts = [wire.status_t(statuses[i]) if i in statuses else None for i in silent]
        return silent, [None if t is None else now - t for t in ts]

    @staticmethod
    def _last_heard(ages: list[float | None]) -> str:
        """How old the silent vehicles' newest statuses are: tells a command that never reached them (a fresh
        status without the ack) from statuses that stopped coming (an old one)."""
        known = sorted(a for a in ages if a is not None)
        if not known:
            return " (no status from any of them)"
        fresh = sum(1 for a in known if a <= STALE_STATUS_S)
        return (f" (their newest status {known[0]:.1f}-{known[-1]:.1f} s old: {fresh} of {len(ages)} heard from"
                f" in the last {STALE_STATUS_S:g} s"
                f"{'; ' + str(len(ages) - len(known)) + ' never' if len(known) < len(ages) else ''})")

    @staticmethod
    def all_in(ids, phase: str | tuple[str, ...]):
        phases = (phase,) if isinstance(phase, str) else phase
        return lambda s: all(s.get(i, {}).get("phase") in phases for i in ids)

    # ------------------------------------------------------------------------------------------ the flight

    def run(self, ready_timeout_s: float = 60.0, takeoff_timeout_s: float = 40.0,
            land_timeout_s: float = 40.0) -> Timeline:
        tl = self.timeline
        self.wait_until("every agent ready", lambda s: all(s.get(i, {}).get("ready") for i in self.ids),
                        ready_timeout_s)
        try:
            tl.takeoff_t = self.fleet.now()
            self.command("takeoff")
            self.wait_until("every vehicle READY at take-off altitude", self.all_in(self.ids, "READY"),
                            takeoff_timeout_s)
            start_t = self.fleet.now() + START_LEAD_S
            self.command("start", start_t=start_t)
            tl.start_t = start_t
            end_t = start_t + self.sc.duration
            self.wait_until("the end of the formation phase", lambda s: self.fleet.now() >= end_t,
                            end_t - self.fleet.now() + 5.0)
        except KeyboardInterrupt:
            tl.events.append(f"{self.fleet.now():.2f} interrupted: landing")
        except RunAborted:
            try:  # land whoever still listens, then report the original problem
                self.land(land_timeout_s)
            except RunAborted:
                pass
            raise
        self.land(land_timeout_s)
        return tl

    def land(self, timeout_s: float) -> None:
        tl = self.timeline
        if tl.land_t is not None:
            return
        tl.land_t = self.fleet.now()
        self.command("land")
        self.wait_until("every vehicle LANDED", self.all_in(self.ids, ("LANDED", "IDLE")), timeout_s,
                        interruptible=False)
        tl.landed_t = self.fleet.now()


def finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)
