"""The run recorder: every sample under `formation/<fleet>/**` into DIR/log.mcap, plus derived topics.

    python -m launcher.recorder --fleet F --out DIR/log.mcap [--scenario DIR/scenario.toml]
                                [--zenoh CFG.json5] [--epoch E --speed X]

Two front ends share one `Recorder` (decode, derive, write; single-threaded):
  - the process above: a Zenoh subscriber whose callback only stamps the sample with the run clock and puts
    it on a queue (never blocks Zenoh's thread); the main thread drains the queue into the Recorder.
    SIGINT / SIGTERM finish the file (summary + footer) and exit 0. It prints one line, "recording ...",
    once its subscriber is declared (the launcher and the tests wait for it).
  - `InProcessRecorder` for the lockstep `--inproc` mode, fed directly: `rec.write(key, payload, log_time_s)`.
With a scenario, the recorder also writes the formation error, each vehicle's tracking error and a Foxglove
3D scene every `derived_period_s` of state time, from the latest state of each vehicle (sample and hold),
one control tick late so that all vehicles' states of a tick are in; times are the states' own t.
Layout and durability of the file: launcher/logfile.py.
"""

from __future__ import annotations

import argparse
import math
import queue
import signal
import sys
import time
from pathlib import Path

import msgpack

from agent.bus import zenoh_error_text
from agent.formation import FormationPlan
from agent.scenario import Scenario, ScenarioError, load_scenario
from agent.signals import stop_on_signals
from launcher import scene
from launcher.logfile import (
    CMD_TOPIC,
    FLUSH_INTERVAL_S,
    FORMATION_ERROR_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    UNDECODED_TOPIC,
    LogWriter,
    error_topic,
    state_topic,
    status_topic,
)
from launcher.metrics import edge_errors_now

DERIVED_PERIOD_S = 0.05  # run-clock period of /formation/error and /vehicle/<id>/error (20 Hz)
SCENE_PERIOD_S = 0.1  # run-clock period of /scene and /tf (10 Hz)
TICK_EPS_S = 1e-6  # states closer in t than this belong to one control tick
POLL_S = 0.1  # the writer's queue wait: also the granularity of the flush timer and of the stop check


def split_key(key: str) -> tuple[str, int | None]:
    """formation/<fleet>/vehicle/<id>/<kind> -> (kind, id); formation/<fleet>/cmd -> ("cmd", None)."""
    parts = key.split("/")
    if len(parts) == 5 and parts[2] == "vehicle":
        try:
            return parts[4], int(parts[3])
        except ValueError:
            return "other", None
    if len(parts) == 3 and parts[2] == "cmd":
        return "cmd", None
    return "other", None


def _next_grid(t_s: float, period_s: float) -> float:
    """The next multiple of period_s after t_s: a fixed grid, so the rate does not alias with the sample rate."""
    return (math.floor(t_s / period_s + 1e-6) + 1.0) * period_s


class Recorder:
    """Decodes bus samples into the log's JSON topics and derives the formation error. Not thread-safe."""

    def __init__(self, log_path: str | Path, scenario: str | Path | Scenario | None = None,
                 flush_interval_s: float = FLUSH_INTERVAL_S, derived_period_s: float = DERIVED_PERIOD_S,
                 scene_period_s: float = SCENE_PERIOD_S, metadata: dict[str, str] | None = None):
        sc, text = None, None
        if isinstance(scenario, Scenario):
            sc = scenario
        elif scenario is not None:
            sc = load_scenario(scenario)
            text = Path(scenario).read_bytes()
        self.scenario = sc
        self.plan = FormationPlan(sc) if sc is not None else None
        meta = {"scenario": sc.name if sc else "", "fleet": sc.fleet if sc else ""} | (metadata or {})
        self.log = LogWriter(log_path, flush_interval_s, metadata=meta)
        if text is not None:
            self.log.attach("scenario.toml", text, 0.0, "application/toml")
        self.derived_period_s = derived_period_s
        self.scene_period_s = scene_period_s
        self.positions: dict[int, tuple[float, float, float]] = {}
        self.phases: dict[int, str] = {}
        self.start_t: float | None = None
        self._next_derived_t = -math.inf
        self._latest_t = -math.inf  # the newest state t seen (sender's run clock), s
        self._next_scene_t = -math.inf
        self.undecoded = 0
        self.written = 0

    # ------------------------------------------------------------------------------------------ input

    def write(self, key: str, payload: bytes, log_time_s: float) -> None:
        """One bus sample received at run time log_time_s (s)."""
        kind, vid = split_key(key)
        try:
            m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except Exception:  # garbage on the bus is logged, never fatal
            m = None
        if not isinstance(m, dict) or kind == "other":
            self.undecoded += 1
            self.log.write(UNDECODED_TOPIC, {"key": key, "hex": bytes(payload[:256]).hex()}, log_time_s)
            return
        t = m.get("t")
        pub_t = float(t) if isinstance(t, int | float) and math.isfinite(t) else None
        if kind == "state":
            self.log.write(state_topic(vid), m, log_time_s, pub_t)
            p = m.get("p")
            if (pub_t is not None and isinstance(p, list | tuple) and len(p) == 3
                    and all(isinstance(x, int | float) for x in p)):
                # A state newer than all so far opens a new control tick: the previous tick is complete
                # (every vehicle's state of it is in), so derive from it before this one overwrites it.
                if (math.isfinite(self._latest_t) and pub_t > self._latest_t + TICK_EPS_S
                        and self._latest_t >= self._next_derived_t):
                    self._derive(self._latest_t)
                self._latest_t = max(self._latest_t, pub_t)
                self.positions[vid] = (float(p[0]), float(p[1]), float(p[2]))
                self.phases[vid] = str(m.get("phase", ""))
        elif kind == "status":
            self.log.write(status_topic(vid), m, log_time_s, pub_t)
            st = m.get("start_t")
            if self.start_t is None and isinstance(st, int | float):
                self.start_t = float(st)
        elif kind == "cmd":
            self.log.write(CMD_TOPIC, m, log_time_s, pub_t)
            if m.get("cmd") == "start" and isinstance(m.get("start_t"), int | float):
                self.start_t = float(m["start_t"])
        else:
            self.undecoded += 1
            self.log.write(UNDECODED_TOPIC, {"key": key, "hex": bytes(payload[:256]).hex()}, log_time_s)
            return
        self.written += 1

    def tick(self) -> None:
        """Called when idle: closes the chunk in progress once the flush interval is over."""
        self.log.maybe_flush()

    # ---------------------------------------------------------------------------------------- derived

    def _derive(self, t_s: float) -> None:
        """Derived topics at state time t_s from the latest state of every vehicle (sample and hold)."""
        if self.scenario is None:
            return
        self._next_derived_t = _next_grid(t_s, self.derived_period_s)
        sc, plan = self.scenario, self.plan
        ft = t_s - self.start_t if self.start_t is not None else 0.0
        pos = dict(self.positions)
        for v in sc.vehicles:  # a virtual leader that publishes nothing flies its plan exactly
            if v.role == "virtual" and v.id not in pos:
                pos[v.id] = plan.desired(v.id, max(0.0, ft))[0]
        errs = edge_errors_now(sc, plan, pos, ft)
        if errs:
            self.log.write(FORMATION_ERROR_TOPIC, {
                "t": t_s, "formation_t": ft, "error_m": max(e for _, _, e in errs),
                "edges": [{"from": j, "to": i, "error_m": e} for j, i, e in errs]}, t_s)
        desired = {}
        for v in sc.vehicles:
            pd = plan.desired(v.id, max(0.0, ft))[0]
            desired[v.id] = pd
            p = self.positions.get(v.id)
            if p is not None and v.role != "virtual":
                self.log.write(error_topic(v.id), {
                    "t": t_s, "formation_t": ft, "tracking_error_m": math.dist(p, pd),
                    "altitude_error_m": abs(p[2] - pd[2]), "p": list(p), "p_desired": list(pd)}, t_s)
        if t_s >= self._next_scene_t:
            self._next_scene_t = _next_grid(t_s, self.scene_period_s)
            virtual = {v.id for v in sc.vehicles if v.role == "virtual"}
            self.log.write(SCENE_TOPIC, scene.scene_update(t_s, pos, desired, self.phases,
                                                           [(e.parent, e.child) for e in sc.edges], virtual), t_s)
            self.log.write(TF_TOPIC, scene.frame_transforms(t_s, pos), t_s)

    # ------------------------------------------------------------------------------------------ close

    def close(self) -> None:
        self.log.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


InProcessRecorder = Recorder  # the name the lockstep launcher uses


# --------------------------------------------------------------------------------------------- process


def record_zenoh(rec: Recorder, fleet: str, cfg, clock, stop, on_ready=None) -> int:
    """Subscribe `formation/<fleet>/**` and feed `rec` until stop() is true. Returns the samples received."""
    import zenoh

    q: queue.SimpleQueue = queue.SimpleQueue()
    now = clock.now

    def on_sample(sample) -> None:  # Zenoh's thread: stamp and hand over, nothing else
        q.put((str(sample.key_expr), sample.payload.to_bytes(), now()))

    n = 0
    with zenoh.open(cfg) as session:
        sub = session.declare_subscriber(f"formation/{fleet}/**", on_sample)
        if on_ready is not None:
            on_ready()
        try:
            while not stop():
                try:
                    item = q.get(timeout=POLL_S)
                except queue.Empty:
                    rec.tick()
                    continue
                rec.write(*item)
                n += 1
        finally:
            sub.undeclare()
            while True:  # what arrived before the undeclare still goes into the file
                try:
                    rec.write(*q.get_nowait())
                    n += 1
                except queue.Empty:
                    break
    return n


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m launcher.recorder",
                                description="Record formation/<fleet>/** into an MCAP run log.")
    p.add_argument("--fleet", required=True)
    p.add_argument("--out", required=True, help="the MCAP file (a directory gets DIR/log.mcap)")
    p.add_argument("--scenario", default=None, help="scenario file: derived topics (formation error, 3D scene)")
    p.add_argument("--zenoh", default=None, metavar="CFG", help="Zenoh JSON5 config (default: loopback peer)")
    p.add_argument("--epoch", type=float, default=None, help="run clock epoch, s (default FORMATION_EPOCH)")
    p.add_argument("--speed", type=float, default=None, help="run clock speed (default FORMATION_SPEED or 1)")
    return p


def main(argv: list[str] | None = None) -> int:
    from agent.bus import zenoh_config
    from agent.clock import clock_from_args

    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if out.suffix != ".mcap":
        out = out / "log.mcap"
    try:
        clock = clock_from_args(args.speed, args.epoch)
        sc = load_scenario(args.scenario) if args.scenario else None
        cfg = zenoh_config(sc.network if sc else None, args.zenoh)
    except (ValueError, ScenarioError) as exc:  # ScenarioError is a ValueError; zenoh config errors too
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError on a bad --zenoh file
        where = f"--zenoh {args.zenoh}: " if args.zenoh else ""
        print(f"recorder: error: {where}{zenoh_error_text(exc)}", file=sys.stderr)
        return 2
    stopped = stop_on_signals(signal.SIGINT, signal.SIGTERM)
    meta = {"speed": str(clock.speed), "epoch": repr(clock.epoch_s), "wall_start": repr(time.time())}
    rec = Recorder(out, args.scenario, metadata=meta)
    try:
        n = record_zenoh(rec, args.fleet, cfg, clock, stopped,
                         on_ready=lambda: print(f"recorder: recording formation/{args.fleet}/** to {out}",
                                                flush=True))
    finally:
        rec.close()
    print(f"recorder: {n} samples, {rec.log.count} messages written to {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
