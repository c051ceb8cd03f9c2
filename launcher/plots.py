"""The run's figures, as the paper's Figs 4-7: DIR/plots/xy.png, altitude.png, formation_error.png.

`make_plots(DIR)` draws one run; `make_plots(DIR, other=DIR_B)` also draws the two overlaid (solid A,
dashed B: e.g. with and without integral action) into DIR/plots/vs-<name of DIR_B>/.
Figures are rendered by matplotlib's Agg canvas directly (matplotlib.figure.Figure + FigureCanvasAgg), never
through pyplot, so no display, no global backend switch and no state shared between calls.
Positions world ENU, metres; the time axis is formation time (s since the start command's start_t).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from launcher import metrics as mx
from launcher.rundata import RunData, RunError, load_run
from launcher.scene import colour

PLOT_DIR = "plots"
DPI = 120
SIZE_IN = (7.0, 5.0)
ERROR_GRID_S = 0.05  # time step of the formation-error curve, s


@dataclass(frozen=True)
class Curves:
    """What the three figures draw of one run."""

    label: str
    start_t: float  # the time axis' zero (run clock, s)
    tracks: dict[int, mx.Track]  # vehicles with a body
    leader_xy: np.ndarray | None  # (N, 2) the virtual leader's path
    desired_z: dict[int, tuple[np.ndarray, np.ndarray]]  # vid -> (ft_s, z_d)
    error: mx.FormationErrorSeries | None
    convergence_ft_s: float | None
    takeoff_span: tuple[float, float] | None  # formation-time span shaded as take-off
    landing_span: tuple[float, float] | None


def run_label(run: RunData) -> str:
    from launcher.report import integral_action

    sc = run.scenario
    gains = f"zeta={sc.control.zeta:g}"
    if any(v.role == "leader" for v in sc.vehicles):
        gains += f", leader ki={sc.leader.ki:g}"
    return f"{run.run_dir.resolve().name}: {gains}" + ("" if integral_action(sc) else " (no integral)")


def curves(run: RunData) -> Curves:
    sc = run.scenario
    rng = run.t_range
    start = run.start_t if run.start_t is not None else rng[0]
    bodies = {v.id for v in sc.vehicles if v.role != "virtual"}
    tracks = {vid: tr for vid, tr in run.tracks.items() if vid in bodies and len(tr)}
    heads = [v for v in sc.vehicles if v.role == "virtual"]  # a real leader is drawn as a vehicle
    leader_xy = None
    if heads:
        hid = heads[0].id
        if hid in run.tracks and len(run.tracks[hid]):
            leader_xy = run.tracks[hid].p_m[:, :2]
        else:
            ft = np.arange(0.0, sc.duration + ERROR_GRID_S, 0.1)
            leader_xy = mx.desired_positions(run.plan, hid, ft)[:, :2]
    desired_z = {}
    for vid, tr in tracks.items():
        ft = np.arange(max(0.0, tr.t_s[0] - start), tr.t_s[-1] - start, 0.1)
        desired_z[vid] = (ft, mx.desired_positions(run.plan, vid, ft)[:, 2])
    grid = np.arange(rng[0], rng[1], ERROR_GRID_S)
    err = mx.formation_error_series(sc, run.plan, run.tracks, start, grid) if len(grid) > 1 else None
    conv = None
    win = run.formation_window()
    if err is not None and win is not None:
        sel = (err.t_s >= win[0]) & (err.t_s <= win[1])
        conv = mx.convergence_time(err.ft_s[sel], err.error_m[sel])
    takeoff = run.first_command_t("takeoff")
    land = run.first_command_t("land", after_s=start if run.start_t is not None else None)
    takeoff_span = (takeoff - start, 0.0) if takeoff is not None and run.start_t is not None else None
    landing_span = (land - start, rng[1] - start) if land is not None and land < rng[1] else None
    return Curves(run_label(run), start, tracks, leader_xy, desired_z, err, conv, takeoff_span, landing_span)


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=SIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_xy(runs: list[Curves], path: Path) -> Path:
    fig, ax = _figure()
    for n, c in enumerate(runs):
        ls, a = ("-", 1.0) if n == 0 else ("--", 0.7)
        if c.leader_xy is not None:
            ax.plot(c.leader_xy[:, 0], c.leader_xy[:, 1], ls, color="0.5", lw=1.0, alpha=a,
                    label="virtual leader" if n == 0 else None)
            ax.plot(*c.leader_xy[-1], "*", color="0.5", ms=9, alpha=a)
        for vid, tr in sorted(c.tracks.items()):
            col = tuple(colour(vid)[k] for k in "rgb")
            ax.plot(tr.p_m[:, 0], tr.p_m[:, 1], ls, color=col, lw=1.2, alpha=a,
                    label=f"vehicle {vid}" if n == 0 else None)
            ax.plot(*tr.p_m[0, :2], "s", color=col, ms=7, mfc="none" if n else col, alpha=a)
            ax.plot(*tr.p_m[-1, :2], "o", color=col, ms=7, mfc="none" if n else col, alpha=a)
    if len(runs) > 1:
        for n, c in enumerate(runs):
            ax.plot([], [], "-" if n == 0 else "--", color="k", label=c.label)
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title("XY paths (squares: initial, circles: final)")
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def plot_altitude(runs: list[Curves], path: Path) -> Path:
    fig, ax = _figure()
    _shade_phases(ax, runs[0])
    for n, c in enumerate(runs):
        ls, a = ("-", 1.0) if n == 0 else ("--", 0.8)
        for vid, tr in sorted(c.tracks.items()):
            col = tuple(colour(vid)[k] for k in "rgb")
            ax.plot(tr.t_s - c.start_t, tr.p_m[:, 2], ls, color=col, lw=1.2, alpha=a,
                    label=f"vehicle {vid}" if n == 0 else None)
            if n == 0 and vid in c.desired_z:
                ft, zd = c.desired_z[vid]
                ax.plot(ft, zd, ":", color=col, lw=0.8)
    if len(runs) > 1:
        for n, c in enumerate(runs):
            ax.plot([], [], "-" if n == 0 else "--", color="k", label=c.label)
    ax.plot([], [], ":", color="k", lw=0.8, label="desired")
    ax.set_xlabel("time since start [s]")
    ax.set_ylabel("altitude z [m]")
    ax.grid(True, alpha=0.3)
    ax.set_title("Altitude")
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def _shade_phases(ax, c: Curves) -> None:
    if c.takeoff_span:
        ax.axvspan(*c.takeoff_span, color="tab:green", alpha=0.12, label="take-off")
    if c.landing_span:
        ax.axvspan(*c.landing_span, color="tab:red", alpha=0.12, label="landing")


def plot_formation_error(runs: list[Curves], path: Path) -> Path:
    fig, ax = _figure()
    _shade_phases(ax, runs[0])
    for n, c in enumerate(runs):
        if c.error is None:
            continue
        col = "tab:blue" if n == 0 else "tab:orange"
        e = np.where(c.error.error_m > 0, c.error.error_m, np.nan)  # log axis
        conv = "never" if c.convergence_ft_s is None else f"{c.convergence_ft_s:.1f} s"
        ax.semilogy(c.error.ft_s, e, "-" if n == 0 else "--", color=col, lw=1.2,
                    label=f"{c.label} (below {mx.CONVERGED_BELOW_M:g} m from {conv})")
        if c.convergence_ft_s is not None:
            ax.axvline(c.convergence_ft_s, color=col, lw=0.8, ls=":")
    ax.axhline(mx.CONVERGED_BELOW_M, color="k", lw=0.8, ls="--")
    ax.axvline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("time since start [s]")
    ax.set_ylabel("formation error max ||(p_i - p_j) - d_ij|| [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title("Formation error")
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def _draw(runs: list[Curves], out: Path) -> list[Path]:
    return [plot_xy(runs, out / "xy.png"), plot_altitude(runs, out / "altitude.png"),
            plot_formation_error(runs, out / "formation_error.png")]


def make_plots(run_dir: str | Path, other: str | Path | None = None, out_dir: str | Path | None = None) -> list[Path]:
    """Write DIR/plots/{xy,altitude,formation_error}.png (or into out_dir); with `other`, the overlaid figures
    go to DIR/plots/vs-<name of other>/ (or out_dir). Returns the paths written. Raises RunError."""
    a = curves(load_run(run_dir))
    base = Path(run_dir) / PLOT_DIR
    if other is None:
        return _draw([a], Path(out_dir) if out_dir else base)
    b = curves(load_run(other))
    paths = _draw([a], base)
    return paths + _draw([a, b], Path(out_dir) if out_dir else base / f"vs-{Path(other).resolve().name}")


def cli_plot(args) -> int:
    """`formation plot DIR [DIR_B] [--out FOLDER]`: 0 and the paths; 2 and one line on failure."""
    try:
        paths = make_plots(args.dir, args.other, args.out)
    except (RunError, OSError) as exc:
        print(f"formation plot: error: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0
