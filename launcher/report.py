"""`DIR/report.json` (DESIGN.md "report.json") from DIR/log.mcap + DIR/scenario.toml; `formation report DIR`.

Windows: the formation phase is [start_t, start_t + duration] of the `start` command (cut at an early
`land` or at the end of the data); "final" values are means over its last 5 s.
Status-derived figures (the agents' own measurements):
  saturated_fraction   saturated ticks / control ticks over the formation phase (counter differences from
                       the last status before the start to the last one in the phase); a per-state "sat"
                       flag, when the states carry one, wins
  failsafe             the first failsafe a vehicle's statuses report anywhere in the run, else null
  comms.state_age_ms   p50: median of the agents' p50s over the phase; p99: the worst p99; max: the worst max;
                       only agents with parents count (a leader hears no states). Without statuses,
                       the recorder's own receive-time minus sender-t ages stand in.
  comms.rejected       the sum over agents of their largest reported total of rejected messages (whole run)
  loop                 rate_hz: mean over agents of the median reported rate in the phase; jitter_ms_p99:
                       the worst reported; deadline_misses: sum of the largest reported counts (whole run).
                       Without statuses, derived from the spacing of the state timestamps.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from statistics import median

import numpy as np

from launcher import metrics as mx
from launcher.rundata import RunData, RunError, load_run

REPORT_NAME = "report.json"
ROUND_DIGITS = 6


def _r(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), ROUND_DIGITS)


def _num(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _get(m: dict, *path):
    for k in path:
        if not isinstance(m, dict):
            return None
        m = m.get(k)
    return m


def _in(lst, a: float, b: float):
    return [s for t, s in lst if a <= t <= b]


# ------------------------------------------------------------------------------------------- pieces


def formation_figures(run: RunData) -> tuple[dict, float | None, mx.FormationErrorSeries | None]:
    win = run.formation_window()
    if win is None:
        run.warnings.append("no start command (and no start_t in the statuses): no formation phase to measure")
        return {"final": None, "rms": None, "max": None}, None, None
    start, end = win
    dt = 1.0 / max(1.0, min(run.scenario.control.rate_hz, 200.0))
    grid = np.arange(start, end + 0.5 * dt, dt)
    s = mx.formation_error_series(run.scenario, run.plan, run.tracks, start, grid)
    last = s.ft_s >= (end - start) - mx.FINAL_WINDOW_S
    if end - start < run.scenario.duration - 1e-6:
        run.warnings.append(f"the formation phase ran {end - start:.1f} s of {run.scenario.duration:g} s; "
                            "final values use its last 5 s")
    return ({"final": _r(mx.finite_mean(s.error_m[last])), "rms": _r(mx.finite_rms(s.error_m)),
             "max": _r(mx.finite_max(s.error_m))}, _r(mx.convergence_time(s.ft_s, s.error_m)), s)


def _counter_delta(statuses: list[tuple[float, dict]], start: float, end: float, *path) -> float | None:
    before = [s for t, s in statuses if t <= start and _num(_get(s, *path))]
    during = [s for t, s in statuses if start < t <= end and _num(_get(s, *path))]
    if not during:
        return None
    base = _get(before[-1], *path) if before else _get(during[0], *path)
    d = _get(during[-1], *path) - base
    return d if d >= 0 else _get(during[-1], *path)  # a restarted agent: its counters restarted too


def saturated_fraction(run: RunData, vid: int, win: tuple[float, float] | None) -> float | None:
    tr = run.tracks.get(vid)
    if win is None:
        return None
    a, b = win
    if tr is not None and tr.saturated is not None:
        sel = (tr.t_s >= a) & (tr.t_s <= b)
        return float(np.mean(tr.saturated[sel])) if sel.any() else None
    lst = run.statuses.get(vid, [])
    sat = _counter_delta(lst, a, b, "saturated_ticks")
    ticks = _counter_delta(lst, a, b, "loop", "ticks")
    if sat is None or not ticks:
        return None
    return min(1.0, max(0.0, sat / ticks))


def first_failsafe(run: RunData, vid: int) -> str | None:
    for _, s in run.statuses.get(vid, []):
        f = s.get("failsafe")
        if f:
            return str(f)
    return None


def comms_figures(run: RunData, win: tuple[float, float] | None) -> dict:
    a, b = win if win is not None else (-math.inf, math.inf)
    p50s, p99s, maxs, rejected = [], [], [], 0
    for vid, lst in run.statuses.items():
        # An agent without parents (a leader) hears no states: its ages are placeholders, not measurements.
        hears = bool(run.scenario.parents(vid)) if vid in run.scenario.ids else False
        for s in (_in(lst, a, b) if hears else []):
            age = _get(s, "comms", "state_age_ms")
            if isinstance(age, dict):
                p50s += [age["p50"]] if _num(age.get("p50")) else []
                p99s += [age["p99"]] if _num(age.get("p99")) else []
                maxs += [age["max"]] if _num(age.get("max")) else []
        totals = []
        for _, s in lst:
            rej = _get(s, "comms", "rejected")
            if isinstance(rej, dict):
                totals.append(sum(v for v in rej.values() if _num(v)))
            elif _num(rej):
                totals.append(rej)
        rejected += int(max(totals)) if totals else 0
    if p50s:
        age = {"p50": _r(median(p50s)), "p99": _r(max(p99s) if p99s else None), "max": _r(max(maxs) if maxs else None)}
    else:
        ages = np.array([x for lst in run.state_age_ms.values() for x in lst])
        age = ({"p50": _r(float(np.percentile(ages, 50))), "p99": _r(float(np.percentile(ages, 99))),
                "max": _r(float(np.max(ages)))} if len(ages) else {"p50": None, "p99": None, "max": None})
    return {"state_age_ms": age, "rejected": rejected}


def loop_figures(run: RunData, win: tuple[float, float] | None) -> dict:
    a, b = win if win is not None else (-math.inf, math.inf)
    rates, jitters, misses = [], [], 0
    for lst in run.statuses.values():
        rs = [_get(s, "loop", "rate_hz") for s in _in(lst, a, b)]
        rs = [x for x in rs if _num(x)]
        if rs:
            rates.append(median(rs))
        jitters += [x for x in (_get(s, "loop", "jitter_ms_p99") for s in _in(lst, a, b)) if _num(x)]
        ms = [x for x in (_get(s, "loop", "deadline_misses") for _, s in lst) if _num(x)]
        misses += int(max(ms)) if ms else 0
    if rates:
        return {"rate_hz": _r(float(np.mean(rates))), "jitter_ms_p99": _r(max(jitters) if jitters else None),
                "deadline_misses": misses}
    return loop_from_states(run, win)


def loop_from_states(run: RunData, win: tuple[float, float] | None) -> dict:
    """Rate, jitter and misses from the spacing of the state timestamps (no statuses recorded)."""
    period = 1.0 / run.scenario.control.rate_hz
    rates, jit, misses = [], [], 0
    for tr in run.tracks.values():
        t = tr.t_s if win is None else tr.t_s[(tr.t_s >= win[0]) & (tr.t_s <= win[1])]
        if len(t) < 3:
            continue
        dt = np.diff(t)
        rates.append((len(t) - 1) / (t[-1] - t[0]))
        jit.append(float(np.percentile(np.abs(dt - period), 99)) * 1e3)
        misses += int(np.sum(dt > 1.5 * period))
    if not rates:
        return {"rate_hz": None, "jitter_ms_p99": None, "deadline_misses": None}
    return {"rate_hz": _r(float(np.mean(rates))), "jitter_ms_p99": _r(max(jit)), "deadline_misses": misses}


def stability_figures(run: RunData) -> dict:
    from launcher.check import analyse

    res = analyse(run.scenario)
    proto = res["third_order"] if run.scenario.control.zeta > 0 else res["second_order"]
    return {"converges": bool(res["configured"]["converges"]), "gamma_min": _r(proto["gamma_min"]),
            "zeta_max": _r(res["third_order"]["zeta_max"])}


# ---------------------------------------------------------------------------------------------- report


def integral_action(sc) -> bool:
    """Integral action anywhere in the loop: the followers' zeta (eq. 12) or a real leader's ki (eq. 14)."""
    return sc.control.zeta > 0 or (any(v.role == "leader" for v in sc.vehicles) and sc.leader.ki > 0)


def report_from_run(run: RunData) -> dict:
    sc = run.scenario
    fe, conv, _ = formation_figures(run)
    win = run.formation_window()
    vehicles = {}
    for vid in run.vehicle_ids():
        tr = run.tracks.get(vid)
        errs = mx.VehicleErrors(None, None)
        if tr is not None and win is not None:
            errs = mx.vehicle_final_errors(run.plan, tr, win[0], win[1] - mx.FINAL_WINDOW_S, win[1])
        elif tr is None:
            run.warnings.append(f"vehicle {vid}: no states in the log")
        vehicles[str(vid)] = {"tracking_error_final_m": _r(errs.tracking_error_final_m),
                              "altitude_error_final_m": _r(errs.altitude_error_final_m),
                              "saturated_fraction": _r(saturated_fraction(run, vid, win)),
                              "failsafe": first_failsafe(run, vid)}
    return {"scenario": sc.name, "integral": integral_action(sc), "duration_s": sc.duration,
            "formation_error_m": fe, "convergence_time_s": conv, "vehicles": vehicles,
            "comms": comms_figures(run, win), "loop": loop_figures(run, win), "stability": stability_figures(run)}


def compute_report(run_dir: str | Path) -> dict:
    """report.json's object for a run directory. Raises RunError (one line) when it cannot be read."""
    return report_from_run(load_run(run_dir))


def write_report(run_dir: str | Path) -> dict:
    """Compute and write DIR/report.json (atomically: a reader never sees half a file); returns the object."""
    rep = compute_report(run_dir)
    _write(Path(run_dir) / REPORT_NAME, rep)
    return rep


def _write(path: Path, rep: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rep, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def cli_report(args) -> int:
    """`formation report DIR [--no-write]`: 0 and the JSON on stdout; 2 and one line on stderr on failure."""
    try:
        run = load_run(args.dir)
        rep = report_from_run(run)
        if not getattr(args, "no_write", False):
            _write(Path(args.dir) / REPORT_NAME, rep)
    except RunError as exc:
        print(f"formation report: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"formation report: error: {exc}", file=sys.stderr)
        return 2
    for w in run.warnings:
        print(f"formation report: warning: {w}", file=sys.stderr)
    print(json.dumps(rep, indent=2))
    return 0
