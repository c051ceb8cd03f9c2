"""A recorded run as the report and the plots need it: the scenario, per-vehicle tracks, statuses, commands.

`load_run(DIR)` reads DIR/scenario.toml (the effective scenario the launcher wrote, overrides applied; the
copy the recorder attached to the log stands in when the file is missing) and DIR/log.mcap.
Times are run clock, seconds; positions world ENU, metres.
"""

from __future__ import annotations

import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from agent.formation import FormationPlan
from agent.scenario import Scenario, ScenarioError, load_scenario
from launcher.logfile import CMD_TOPIC, LogError, read_log
from launcher.metrics import Track, make_track

LOG_NAME = "log.mcap"
SCENARIO_NAME = "scenario.toml"


class RunError(Exception):
    """A run directory that cannot be analysed; the message is one line for the user."""


@dataclass(frozen=True)
class Command:
    cmd: str
    t_s: float  # the sender's t when present, else the recorder's receive time
    start_t_s: float | None  # start: run time of formation t = 0


@dataclass
class RunData:
    run_dir: Path
    scenario: Scenario
    plan: FormationPlan
    tracks: dict[int, Track]
    statuses: dict[int, list[tuple[float, dict]]]  # vid -> [(status t or receive time, status map)], by time
    commands: list[Command]
    state_age_ms: dict[int, list[float]]  # recorder-side age of each state: receive time - sender t, ms
    truncated: bool
    warnings: list[str] = field(default_factory=list)

    @property
    def start_t(self) -> float | None:
        """The last `start` command's start_t; else the start_t the agents report in their statuses."""
        starts = [c.start_t_s for c in self.commands if c.cmd == "start" and c.start_t_s is not None]
        if starts:
            return starts[-1]
        seen = [s.get("start_t") for lst in self.statuses.values() for _, s in lst]
        seen = [x for x in seen if isinstance(x, int | float)]
        return float(max(set(seen), key=seen.count)) if seen else None

    def first_command_t(self, name: str, after_s: float | None = None) -> float | None:
        ts = [c.t_s for c in self.commands if c.cmd == name and (after_s is None or c.t_s >= after_s)]
        return min(ts) if ts else None

    @property
    def t_range(self) -> tuple[float, float] | None:
        ts = [(tr.t_s[0], tr.t_s[-1]) for tr in self.tracks.values() if len(tr)]
        return (min(a for a, _ in ts), max(b for _, b in ts)) if ts else None

    def formation_window(self) -> tuple[float, float] | None:
        """[start_t, start_t + duration], cut at a `land` sent early and at the end of the data."""
        start, rng = self.start_t, self.t_range
        if start is None or rng is None:
            return None
        end = start + self.scenario.duration
        land = self.first_command_t("land", after_s=start)
        if land is not None and land < end:
            end = land
        end = min(end, rng[1])
        return (start, end) if end > start else None

    def vehicle_ids(self) -> list[int]:
        """Vehicles with a body (the virtual leader has none)."""
        return [v.id for v in self.scenario.vehicles if v.role != "virtual"]


def _scenario(run_dir: Path, attachments: dict[str, bytes]) -> Scenario:
    path = run_dir / SCENARIO_NAME
    if path.is_file():
        return load_scenario(path)
    data = attachments.get(SCENARIO_NAME)
    if data is None:
        raise RunError(f"{path}: no such file (and the log carries no scenario)")
    with tempfile.NamedTemporaryFile("wb", suffix=".toml", delete=False) as f:
        f.write(data)
    try:
        return load_scenario(f.name)
    finally:
        Path(f.name).unlink(missing_ok=True)


def _vid(topic: str) -> int | None:
    parts = topic.split("/")  # /vehicle/<id>/<kind>
    if len(parts) == 4 and parts[1] == "vehicle":
        try:
            return int(parts[2])
        except ValueError:
            return None
    return None


def load_run(run_dir: str | Path) -> RunData:
    """Raises RunError (one line) on a missing directory, log or scenario, or a log that is not MCAP."""
    d = Path(run_dir)
    if not d.is_dir():
        raise RunError(f"{d}: no such run directory")
    try:
        log = read_log(d / LOG_NAME)
    except LogError as exc:
        raise RunError(str(exc)) from None
    try:
        sc = _scenario(d, log.attachments)
    except ScenarioError as exc:
        raise RunError(str(exc)) from None
    states: dict[int, list[dict]] = defaultdict(list)
    ages: dict[int, list[float]] = defaultdict(list)
    statuses: dict[int, list[tuple[float, dict]]] = defaultdict(list)
    commands: list[Command] = []
    for m in log.messages:
        if not isinstance(m.data, dict):
            continue
        if m.topic == CMD_TOPIC:
            name, t, st = m.data.get("cmd"), m.data.get("t"), m.data.get("start_t")
            if isinstance(name, str):
                commands.append(Command(name, float(t) if isinstance(t, int | float) else m.log_time_s,
                                        float(st) if isinstance(st, int | float) else None))
            continue
        vid = _vid(m.topic)
        if vid is None:
            continue
        if m.topic.endswith("/state"):
            states[vid].append(m.data)
            t = m.data.get("t")
            if isinstance(t, int | float):
                ages[vid].append((m.log_time_s - float(t)) * 1e3)
        elif m.topic.endswith("/status"):
            t = m.data.get("t")
            statuses[vid].append((float(t) if isinstance(t, int | float) else m.log_time_s, m.data))
    for lst in statuses.values():
        lst.sort(key=lambda x: x[0])
    commands.sort(key=lambda c: c.t_s)
    run = RunData(d, sc, FormationPlan(sc), {vid: make_track(vid, s) for vid, s in states.items()},
                  dict(statuses), commands, dict(ages), log.truncated)
    if log.truncated:
        run.warnings.append(f"{d / LOG_NAME}: the log ends without its footer (recorder killed?); "
                            "using everything up to the last complete chunk")
    if not any(len(tr) for tr in run.tracks.values()):
        raise RunError(f"{d / LOG_NAME}: no vehicle states in the log")
    return run
