"""The measurement matrix of docs/PERFORMANCE.md, and its tables and figure.

    python -m bench.matrix run --out bench/results/perf.jsonl [--runs 3] [--only scale,inproc,agent]
    python -m bench.matrix report bench/results/perf.jsonl [--figure docs/figures/perf-scale.png]

`run` repeats every configuration --runs times, interleaved (pass 1 of everything, then pass 2, ...), each
benchmark as its own `python -m bench.<name> --json` process, appending one JSON line per run: {"bench",
"args", "result", "load1" (1-min load average before the run), "t"}. A run that fails is recorded with
"error". `report` prints Markdown tables of per-figure medians over the runs and draws CPU and state age
against N (matplotlib, Agg).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from launcher.argtypes import at_least, names
from launcher.supervise import dies_with_this_process

# (vehicles, control rate Hz, Zenoh topology, simulated vehicles per sim process, agents per agent process): the
# peer mesh where it is the launcher's default, one router where the mesh's N^2 links cost more than the extra hop
# (16 at 100 Hz is measured both ways). One sim and one agent process per vehicle (PX4 SITL's shape) everywhere,
# and again with 4 vehicles per sim process (`--sims-per-process`, shared wake-ups) where the machine is tight, and
# with the agents grouped alike (`--agents-per-process`). 48 vehicles at 50 Hz with one sim each want ~290 % of
# this 2-core machine and do not fly (docs/PERFORMANCE.md); they are measured at 20 Hz too.
SCALE = [(4, 100, "mesh", 1, 1), (8, 100, "mesh", 1, 1), (16, 100, "mesh", 1, 1), (16, 100, "router", 1, 1),
         (16, 100, "mesh", 4, 1), (16, 100, "mesh", 4, 4), (4, 50, "mesh", 1, 1), (8, 50, "mesh", 1, 1),
         (16, 50, "mesh", 1, 1), (32, 50, "router", 1, 1), (32, 50, "router", 4, 1), (32, 50, "router", 4, 4),
         (48, 20, "router", 1, 1), (48, 50, "router", 8, 1), (48, 50, "router", 8, 8)]
# The same PX4 SITL shape with the agents as the onboard unit runs them (`bench.scale --onboard-agents`), where the
# default agents saturate the machine (the sixteenth pass); their state age includes the wait for the tick.
SCALE_ONBOARD = [(16, 100, "mesh", 1, 1), (32, 50, "router", 1, 1)]
# The same shape with the sims' inner loop compiled ahead of time (`--sim-kernel aot`, the seventeenth pass), with
# the default agents and the onboard ones; and 32 at 50 Hz with those sims 4 per process, still an agent each (the
# eighteenth pass: all three 32 @ 50 Hz targets).
SCALE_AOT = [(16, 100, "mesh", 1, 1), (32, 50, "router", 1, 1), (32, 50, "router", 4, 1)]
SCALE_WINDOW_S = 10.0
INPROC = [1, 16, 64]
INPROC_WORKERS = [1, 2]
INPROC_DURATION_S = 10.0
BENCHES = ("agent", "inproc", "scale")  # what `run --only` may name


def _load1() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def _one(bench: str, args: list[str], timeout: float) -> dict:
    row = {"bench": bench, "args": args, "load1": _load1(), "t": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    try:
        # SIGINT, a Ctrl-C, when this process dies however it dies: the benchmark then stops what it started.
        out = subprocess.run([sys.executable, "-m", f"bench.{bench}", *args, "--json"], capture_output=True,
                             text=True, timeout=timeout, preexec_fn=dies_with_this_process(signal.SIGINT))
        if out.returncode != 0:
            row["error"] = (out.stderr.strip().splitlines() or [f"exit {out.returncode}"])[-1]
        else:
            row["result"] = json.loads(out.stdout.strip().splitlines()[-1])
    except subprocess.TimeoutExpired:
        row["error"] = f"timeout {timeout:g} s"
    return row


def run(out: Path, runs: int, only: set[str], max_n: int = 10**6, pause_s: float = 0.0) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    for k in range(runs):
        jobs = []
        if "agent" in only:
            jobs.append(("agent", ["--startup-runs", "3"], 180.0))
        if "inproc" in only:
            jobs += [("inproc", ["--vehicles", str(n), "--duration", str(INPROC_DURATION_S), "--workers", str(w)],
                      600.0) for n in INPROC for w in INPROC_WORKERS]
        if "scale" in only:
            jobs += [("scale", ["--vehicles", str(n), "--rate", str(hz), "--duration", str(SCALE_WINDOW_S),
                                "--topology", topo, "--sims-per-process", str(k), "--agents-per-process", str(ka)],
                      400.0) for n, hz, topo, k, ka in SCALE if n <= max_n]
            jobs += [("scale", ["--vehicles", str(n), "--rate", str(hz), "--duration", str(SCALE_WINDOW_S),
                                "--topology", topo, "--sims-per-process", str(k), "--agents-per-process", str(ka),
                                "--onboard-agents"], 400.0) for n, hz, topo, k, ka in SCALE_ONBOARD if n <= max_n]
            jobs += [("scale", ["--vehicles", str(n), "--rate", str(hz), "--duration", str(SCALE_WINDOW_S),
                                "--topology", topo, "--sims-per-process", str(k), "--agents-per-process", str(ka),
                                "--sim-kernel", "aot", *extra], 400.0)
                     for n, hz, topo, k, ka in SCALE_AOT if n <= max_n for extra in ([], ["--onboard-agents"])]
        for bench, args, timeout in jobs:
            # This VM's cores run slower under sustained load (bench.agent's control law: 11.9 us on an idle
            # machine, 15.0 us inside a back-to-back matrix); a pause lets each run start from the same state.
            time.sleep(pause_s)
            row = _one(bench, args, timeout)
            row["pass"] = k + 1
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(f"[pass {k + 1}] {bench} {' '.join(args)}: load {row['load1']:.2f} "
                  f"{row.get('error') or 'ok'}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------- report


def _med(rows: list[dict], *path):
    xs = []
    for r in rows:
        x = r
        for p in path:
            x = None if x is None else x.get(p)
        if isinstance(x, int | float):
            xs.append(x)
    return statistics.median(xs) if xs else None


def _in_formation(rows: list[dict]) -> str:
    """The fewest vehicles flying the formation at a run's window end (bench.scale's in_formation; "-" before it)."""
    xs = [r["in_formation"] for r in rows if isinstance(r.get("in_formation"), int)]
    return f"{min(xs)} / {rows[0]['vehicles']}" if xs else "-"


def _fmt(x, nd=1):
    if x is None:
        return "-"
    return f"{x:.{nd}f}"


def _router(rs: list[dict]) -> str:
    """' (router x)' when the fleet went through a router (its CPU is inside the total)."""
    r = _med(rs, "router_cpu_percent")
    return "" if r is None else f" (router {r:.1f})"


class RowsError(ValueError):
    """A rows file that cannot be read or parsed (the message names the file and the line)."""


def load_rows(path: Path) -> list[dict]:
    try:
        text = path.read_text()
    except OSError as e:
        raise RowsError(f"{path}: {e.strerror or e}") from None
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not _is_row(row):
            raise RowsError(f"{path}: line {i} is not a row of bench.matrix run")
        rows.append(row)
    if not rows:
        raise RowsError(f"{path}: no rows")
    return rows


# What `report` reads of a row (as `_one` writes it) and of each benchmark's result.
_RESULT_KEYS = {"scale": ("vehicles", "rate_hz"), "inproc": ("vehicles",), "agent": ()}


def _is_row(row) -> bool:
    if not (isinstance(row, dict) and row.get("bench") in BENCHES and isinstance(row.get("args"), list)
            and isinstance(row.get("load1"), int | float) and isinstance(row.get("t"), str)):
        return False
    if "result" in row:
        res = row["result"]
        return isinstance(res, dict) and all(isinstance(res.get(k), int | float) for k in _RESULT_KEYS[row["bench"]])
    return isinstance(row.get("error"), str)


def scale_runs(rows: list[dict]) -> dict[tuple, list[dict]]:
    """The scale results of these rows by configuration: (N, rate Hz, topology label, vehicles per sim process,
    agents per process) -> the runs' results. The label is the table's ("router, onboard agents, aot sims")."""
    scale: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["bench"] == "scale" and "result" in r:
            res = r["result"]
            topo = (res.get("topology", "mesh") + (", onboard agents" if res.get("onboard_agents") else "")
                    + (f", {res['sim_kernel']} sims" if res.get("sim_kernel", "python") != "python" else "")
                    # the agents ticking parents first (launcher.launch: formation launch's default from 756667a)
                    + (f", stagger {res['tick_stagger_ms']:g} ms" if res.get("tick_stagger_ms") else ""))
            key = (res["vehicles"], res["rate_hz"], topo, res.get("sims_per_process", 1),
                   res.get("agents_per_process", 1))
            scale.setdefault(key, []).append(res)
    return scale


def report(path: Path, figure: Path | None) -> str:
    rows = load_rows(path)
    ok = [r for r in rows if "result" in r]
    lines = []
    scale = scale_runs(ok)
    lines.append("| N | rate Hz | topology | vehicles per sim / agent process | runs | achieved min / p50 Hz | "
                 "misses % | state age p50 / p99 / max ms | "
                 "e2e p50 / p99 ms | CPU agent / sim / total % | RSS agent / sim MB | Zenoh one-way p50 / p99 us "
                 "| age p50 / Zenoh p50 | formation error m | in formation (min of the runs) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (n, hz, topo, k, ka), rs in sorted(scale.items(), key=lambda kv: (-kv[0][1], kv[0][0], *kv[0][2:])):
        age50, z50 = _med(rs, "state_age_ms", "p50"), _med(rs, "zenoh_baseline_us", "one_way_p50")
        ratio = None if not (age50 and z50) else age50 * 1e3 / z50
        miss = _med(rs, "deadline_miss_fraction")
        lines.append(
            f"| {n} | {hz:g} | {topo} | {k} / {ka} | {len(rs)} | {_fmt(_med(rs, 'achieved_rate_hz', 'min'), 2)} / "
            f"{_fmt(_med(rs, 'achieved_rate_hz', 'p50'), 2)} | {_fmt(None if miss is None else 100 * miss, 3)} | "
            f"{_fmt(age50, 2)} / {_fmt(_med(rs, 'state_age_ms', 'p99'), 2)} / "
            f"{_fmt(_med(rs, 'state_age_ms', 'max'))} | "
            f"{_fmt(_med(rs, 'e2e_latency_ms', 'p50'), 2)} / {_fmt(_med(rs, 'e2e_latency_ms', 'p99'), 2)} | "
            f"{_fmt(_med(rs, 'cpu_percent', 'agent_mean'), 2)} / {_fmt(_med(rs, 'cpu_percent', 'sim_mean'), 2)} / "
            f"{_fmt(_med(rs, 'cpu_percent', 'total'))}{_router(rs)} | {_fmt(_med(rs, 'rss_mb', 'agent_max'))} / "
            f"{_fmt(_med(rs, 'rss_mb', 'sim_max'))} | {_fmt(z50, 0)} / "
            f"{_fmt(_med(rs, 'zenoh_baseline_us', 'one_way_p99'), 0)}"
            f" | {_fmt(ratio, 1)}x | {_fmt(_med(rs, 'formation_error_final_m'), 3)} | {_in_formation(rs)} |")
    inproc = {}
    for r in ok:
        if r["bench"] == "inproc":
            res = r["result"]
            inproc.setdefault((res["vehicles"], res.get("workers", 1)), []).append(res)
    lines += ["", "| N | workers | runs | kernel | sim s | wall s | realtime factor |", "|---|---|---|---|---|---|---|"]
    for (n, w), rs in sorted(inproc.items()):
        lines.append(f"| {n} | {w} | {len(rs)} | {rs[0].get('kernel', '-')} | {_fmt(_med(rs, 'sim_seconds'))} | "
                     f"{_fmt(_med(rs, 'wall_seconds'), 2)} | {_fmt(_med(rs, 'realtime_factor'), 2)}x |")
    agent = [r["result"] for r in ok if r["bench"] == "agent"]
    if agent:
        lines += ["", "| figure | median |", "|---|---|"]
        for k in ("control_law_us", "state_encode_us", "state_decode_us", "setpoint_encode_us",
                  "startup_to_first_mavlink_s", "startup_to_first_setpoint_s"):
            lines.append(f"| {k} | {_fmt(_med(agent, k), 2)} |")
        for gap in ("back_to_back", "after_1ms", "after_10ms", "after_10ms_spinning"):
            lines.append(f"| tick_cpu_us.{gap} | {_fmt(_med(agent, 'tick_cpu_us', gap), 1)} |")
        # The host's prices (bench/host_costs.py), every one the runs have (older rows have the first three).
        for cost in dict.fromkeys(c for r in agent for c in r.get("host_us", {})):
            lines.append(f"| host_us.{cost} | {_fmt(_med(agent, 'host_us', cost), 2)} |")
        # One agent alone, 3 parents at 50 Hz (bench/agent_flight.py): the onboard figure of the target.
        for label, key, path, nd in (
                ("flight.cpu_percent (one agent alone)", "flight", ("cpu_percent",), 2),
                ("flight.main_thread_percent", "flight", ("cpu_percent_by_thread", "main"), 2),
                ("flight.rss_mb", "flight", ("rss_mb",), 1),
                ("flight.sim_cpu_percent (its sim, alone)", "flight", ("sim_cpu_percent",), 2),
                ('flight_tick.cpu_percent (the same, state_intake = "tick")', "flight_tick", ("cpu_percent",), 2),
                ("flight_tick.main_thread_percent", "flight_tick", ("cpu_percent_by_thread", "main"), 2),
                ("flight_onboard.cpu_percent (the same, and the systemd unit's ZENOH_RUNTIME)", "flight_onboard",
                 ("cpu_percent",), 2),
                ("flight_onboard.main_thread_percent", "flight_onboard", ("cpu_percent_by_thread", "main"), 2),
                ("flight_onboard_unix.cpu_percent (the same, its Zenoh peer over a Unix socket)",
                 "flight_onboard_unix", ("cpu_percent",), 2),
                ("flight_onboard_unix.main_thread_percent", "flight_onboard_unix", ("cpu_percent_by_thread", "main"),
                 2)):
            lines.append(f"| {label} | {_fmt(_med(agent, key, *path), nd)} |")
    # One agent's CPU at 50 Hz with 3 parents (the target): the scale runs' agents with 3 parents, by fleet size
    # (runs with one agent per process only: a process of several cannot be split).
    three = {k: [r["cpu_percent"]["agent_by_parents"]["3"] for r in rs
                 if "3" in (r["cpu_percent"].get("agent_by_parents") or {})] for k, rs in scale.items() if k[1] == 50}
    if any(three.values()):
        lines += ["", "| N | topology | vehicles per sim | runs | CPU of an agent with 3 parents at 50 Hz, % |",
                  "|---|---|---|---|---|"]
        for (n, _hz, topo, k, _ka), v in sorted(three.items()):
            if v:
                lines.append(f"| {n} | {topo} | {k} | {len(v)} | {statistics.median(v):.2f} |")
    # The host's speed in these runs (bench/host_speed.py; rows from before the twenty-first pass have none).
    speeds = [r["result"]["host_speed"]["before"] for r in ok if "host_speed" in r["result"]]
    if speeds:
        lines += [""] + [f"host speed before the runs' windows ({len(speeds)} runs), {k}: median "
                         f"{statistics.median(x[k] for x in speeds):.1f}, {min(x[k] for x in speeds):.1f}-"
                         f"{max(x[k] for x in speeds):.1f}"
                         for k in ("python_loop_ns", "python_memory_ns", "sha256_ns_per_kib")]
    # Which interpreter ran them (from the twenty-second pass): its build moves every figure (bench/host_speed.py).
    builds = Counter(f"Python {py['version']} ({py['executable']}, libpython {py['libpython']})"
                     for r in ok if isinstance(py := r["result"].get("host_speed", {}).get("interpreter"), dict))
    if builds:
        lines.append(f"interpreter{'s' if len(builds) > 1 else ''} of the runs: "
                     + "; ".join(f"{b}: {n} run{'s' if n > 1 else ''}" for b, n in builds.most_common())
                     + (" (the medians above mix them)" if len(builds) > 1 else ""))
    errors = [r for r in rows if "error" in r]
    loads = [r["load1"] for r in rows]
    lines += ["", f"runs: {len(rows)} ({len(errors)} failed); 1-min load before a run: median "
              f"{statistics.median(loads):.2f}, max {max(loads):.2f}; from {rows[0]['t']} to {rows[-1]['t']}"]
    for r in errors:
        lines.append(f"- failed: {r['bench']} {' '.join(r['args'])}: {r['error']}")
    if figure is not None and scale:
        _figure(scale, figure)
    return "\n".join(lines)


def _topology(label: str) -> tuple[str, str]:
    """A table row's topology label as (mesh | router, its variant: "onboard agents", "aot sims", both, or "").
    The agents' tick stagger is no variant: it is `formation launch`'s default, and every row since 756667a has it."""
    base, *rest = label.split(", ")
    return base, ", ".join(p for p in rest if not p.startswith("stagger "))


def figure_curves(scale: dict) -> dict[float, dict[int, list[dict]]]:
    """The figure's curves: per control rate, N -> the runs of PX4 SITL's shape with the default agents and plain
    sims (a sim and an agent process each); the router's rows where the matrix has both (16 at 100 Hz), the mesh
    otherwise. The onboard agents' and the compiled sims' rows are marked apart."""
    curves: dict[float, dict[int, list[dict]]] = {}
    for (n, hz, label, k, ka), runs in scale.items():
        topo, variant = _topology(label)
        best = curves.setdefault(hz, {})
        if k == 1 and ka == 1 and not variant and topo in ("mesh", "router") and (n not in best or topo == "router"):
            best[n] = runs
    return curves


def _figure(scale: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    curves = figure_curves(scale)
    for hz, marker, color in ((100.0, "o", "tab:blue"), (50.0, "s", "tab:red")):
        best = curves.get(hz, {})
        ns = sorted(best)
        if not ns:
            continue
        rs = [best[n] for n in ns]
        ax1.plot(ns, [_med(r, "cpu_percent", "total") for r in rs], marker=marker, color=color,
                 label=f"total, {hz:g} Hz")
        ax1.plot(ns, [_med(r, "cpu_percent", "agent_mean") * n for n, r in zip(ns, rs, strict=True)],
                 marker=marker, color=color, ls="--", label=f"agents, {hz:g} Hz")
        ax1.plot(ns, [_med(r, "cpu_percent", "sim_mean") * n for n, r in zip(ns, rs, strict=True)],
                 marker=marker, color=color, ls=":", label=f"sims, {hz:g} Hz")
        ax2.plot(ns, [_med(r, "state_age_ms", "p50") for r in rs], marker=marker, color=color,
                 label=f"age p50, {hz:g} Hz")
        ax2.plot(ns, [_med(r, "state_age_ms", "p99") for r in rs], marker=marker, color=color, ls="--",
                 label=f"age p99, {hz:g} Hz")
        ax2.plot(ns, [(_med(r, "zenoh_baseline_us", "one_way_p50") or 0) / 1e3 for r in rs], marker=marker, color=color,
                 ls=":", label=f"bare Zenoh p50, {hz:g} Hz")
    grouped = sorted((key, r) for key, r in scale.items() if key[3] > 1 or key[4] > 1)
    for i, ((n, hz, _topo, k, ka), r) in enumerate(grouped):
        ax1.scatter([n], [_med(r, "cpu_percent", "total")], marker="*", s=90, zorder=3,
                    color="tab:blue" if hz == 100.0 else "tab:red" if hz == 50.0 else "tab:green",
                    label="total, several vehicles per process" if i == 0 else None)
        ax1.annotate(f"{k}/sim {ka}/agent, {hz:g} Hz", (n, _med(r, "cpu_percent", "total")), fontsize=6,
                     xytext=(4, -8), textcoords="offset points")
    variants = sorted((key, r) for key, r in scale.items() if key[3] == 1 and key[4] == 1 and _topology(key[2])[1])
    for i, ((n, hz, topo, _k, _ka), r) in enumerate(variants):  # onboard agents, compiled sims: one sim each
        ax1.scatter([n], [_med(r, "cpu_percent", "total")], marker="^", s=50, zorder=3,
                    color="tab:blue" if hz == 100.0 else "tab:red" if hz == 50.0 else "tab:green",
                    label="total, onboard agents or compiled sims" if i == 0 else None)
        ax1.annotate(_topology(topo)[1] + f", {hz:g} Hz", (n, _med(r, "cpu_percent", "total")), fontsize=6,
                     xytext=(4, 2), textcoords="offset points")
    ax1.axhline(200, color="grey", lw=0.8)
    ax1.set_xlabel("vehicles N (N agents + N sims)")
    ax1.set_ylabel("CPU, % of one core (2 cores = 200 %)")
    ax1.set_title("CPU over the formation window")
    ax1.legend(fontsize=7)
    ax2.set_yscale("log")
    ax2.set_xlabel("vehicles N")
    ax2.set_ylabel("ms")
    ax2.set_title("state age (receive - sender's t)")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.matrix", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--runs", type=at_least(1), default=3)
    r.add_argument("--only", type=names(BENCHES), default=set(BENCHES))
    r.add_argument("--max-n", type=at_least(1), default=10**6, help="skip scale configurations above N vehicles")
    r.add_argument("--pause", type=at_least(0.0, float), default=0.0, help="idle seconds before each run (cool-down)")
    p = sub.add_parser("report")
    p.add_argument("file", type=Path)
    p.add_argument("--figure", type=Path)
    a = ap.parse_args(argv)
    if a.cmd == "run":
        try:  # rows are appended after each run: find out now, not after the first measurement, if they cannot be
            with open(a.out, "a"):
                pass
        except OSError as e:
            print(f"python -m bench.matrix: error: --out {a.out}: {e.strerror or e}", file=sys.stderr)
            return 2
        # SIGTERM as Ctrl-C: the benchmark running is stopped, its own children with it (their death signal)
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        try:
            run(a.out, a.runs, a.only, a.max_n, a.pause)
        except KeyboardInterrupt:
            print(f"python -m bench.matrix: interrupted; the runs finished before it are in {a.out}", file=sys.stderr)
            return 130
        return 0
    try:
        print(report(a.file, a.figure))
    except RowsError as e:
        print(f"python -m bench.matrix: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
