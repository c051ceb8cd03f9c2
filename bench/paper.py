"""Reproduce the paper's two experiments and write docs/PAPER.md (table + figures).

    python -m bench.paper [--inproc] [--speed X] [--only NAME ...] [--out runs/paper]

Each configuration is one `formation launch` (multi-process, real time by default, as a user runs it);
the figures of each run are copied to docs/figures/<name>-*.png and the overlays with/without integral
action to docs/figures/<exp>-integral-vs-none-*.png.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from launcher.argtypes import positive

ROOT = Path(__file__).resolve().parents[1]

RUNS = [
    # name, scenario, overrides
    ("exp1-integral", "scenarios/exp1-static-square.toml", []),
    ("exp1-none", "scenarios/exp1-static-square.toml", ["control.zeta=0", "leader.ki=0"]),
    ("exp1-integral-no-antiwindup", "scenarios/exp1-static-square.toml", ["control.anti_windup=false"]),
    ("exp2-integral", "scenarios/exp2-orbit.toml", []),
    ("exp2-none", "scenarios/exp2-orbit.toml", ["control.zeta=0", "leader.ki=0"]),
]


def run_one(name: str, scenario: str, overrides: list[str], out: Path, inproc: bool, speed: float) -> dict:
    d = out / name
    if d.exists():
        shutil.rmtree(d)
    argv = [sys.executable, "-m", "launcher.cli", "launch", scenario, "--out", str(d), "--quiet", "--speed",
            str(speed)]
    argv += ["--inproc"] if inproc else []
    for o in overrides:
        argv += ["--set", o]
    t0 = time.time()
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    wall = time.time() - t0
    if r.returncode != 0:
        raise SystemExit(f"{name}: formation launch failed ({r.returncode}): {r.stderr.strip()}")
    rep = json.loads((d / "report.json").read_text())
    rep["_wall_s"] = wall
    return rep


def fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.paper")
    ap.add_argument("--inproc", action="store_true")
    ap.add_argument("--speed", type=positive(50.0), default=1.0, help="run-clock speed (formation launch's bound)")
    ap.add_argument("--only", nargs="*", choices=[name for name, _, _ in RUNS], metavar="RUN",
                    help=f"only these runs: {', '.join(name for name, _, _ in RUNS)}")
    ap.add_argument("--out", default="runs/paper")
    ap.add_argument("--doc", default="docs/PAPER.md")
    args = ap.parse_args(argv)
    out = ROOT / args.out
    figs = ROOT / "docs" / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    reports = {}
    for name, scen, ov in RUNS:
        if args.only and name not in args.only:
            continue
        print(f"running {name} ...", flush=True)
        reports[name] = run_one(name, scen, ov, out, args.inproc, args.speed)
        for png in (out / name / "plots").glob("*.png"):
            shutil.copy(png, figs / f"{name}-{png.name}")
    for exp in ("exp1", "exp2"):
        a, b = out / f"{exp}-integral", out / f"{exp}-none"
        if a.exists() and b.exists():
            ov = figs / f"{exp}-overlay"
            subprocess.run([sys.executable, "-m", "launcher.cli", "plot", str(a), str(b), "--out", str(ov)],
                           cwd=ROOT, check=True)
            for png in ov.glob("*.png"):
                shutil.move(png, figs / f"{exp}-integral-vs-none-{png.name}")
            shutil.rmtree(ov, ignore_errors=True)
    (out / "reports.json").write_text(json.dumps(reports, indent=2))
    lines = ["| run | formation error final (m) | convergence (s) | altitude error final per vehicle (m) | "
             "saturated % per vehicle | state age p99 (ms) | wall (s) |", "|---|---|---|---|---|---|---|"]
    for name, rep in reports.items():
        veh = sorted(rep["vehicles"].items(), key=lambda kv: int(kv[0]))
        alt = ", ".join(f"{k}: {fmt(v['altitude_error_final_m'])}" for k, v in veh)
        sat = ", ".join(f"{k}: {fmt(100 * (v['saturated_fraction'] or 0), 1)}" for k, v in veh)
        lines.append(f"| {name} | {fmt(rep['formation_error_m']['final'])} | {fmt(rep['convergence_time_s'], 1)} | "
                     f"{alt} | {sat} | {fmt(rep['comms']['state_age_ms']['p99'], 1)} | {rep['_wall_s']:.0f} |")
    table = "\n".join(lines)
    print(table)
    (out / "table.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
