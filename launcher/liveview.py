"""What the person at the launcher sees: a live table with `rich` on a terminal, plain lines otherwise (CI)."""

from __future__ import annotations

import math
import sys
import time

from agent.formation import FormationPlan
from agent.scenario import Scenario


def formation_error(sc: Scenario, plan: FormationPlan, positions: dict[int, tuple], t: float) -> float | None:
    """max over edges (j -> i) of ||(p_i - p_j) - d_ij(t)|| (DESIGN.md report definition), None if unknown."""
    worst = None
    for e in sc.edges:
        pi, pj = positions.get(e.child), positions.get(e.parent)
        if pi is None or pj is None:
            continue
        d, _ = plan.relative(e.child, e.parent, t)
        err = math.dist([a - b for a, b in zip(pi, pj, strict=True)], d)
        worst = err if worst is None else max(worst, err)
    return worst


class LiveView:
    def __init__(self, sc: Scenario, quiet: bool = False, stream=None):
        self.sc = sc
        self.plan = FormationPlan(sc)
        self.stream = stream or sys.stdout
        self.quiet = quiet
        self.tty = self.stream.isatty() and not quiet
        self._live = None
        self._last_plain = -math.inf
        self._last_what = None
        self._last_draw = 0.0
        self._later: list[str] = []
        if self.tty:
            from rich.console import Console
            from rich.live import Live

            self._console = Console(file=self.stream)
            self._live = Live(console=self._console, refresh_per_second=4, transient=False)
            self._live.start()

    def line(self, msg: str) -> None:
        if self.quiet:
            return
        if self._live is not None:
            self._live.console.print(msg)
        else:
            print(msg, file=self.stream, flush=True)

    def line_later(self, msg: str) -> None:
        """`line(msg)` at the next update: what a signal handler may call. A handler runs between two bytecodes of
        the main thread, maybe in the middle of its own write to the same stream, where a second write raises
        ("reentrant call inside BufferedWriter"); a list append cannot."""
        self._later.append(msg)

    def update_fn(self, fleet):
        def update(what: str, timeline) -> None:
            self._say_later()
            now = fleet.now()
            statuses, states = fleet.snapshot()
            t_form = None if timeline.start_t is None else now - timeline.start_t
            positions = {i: tuple(s["p"]) for i, s in states.items() if isinstance(s.get("p"), list | tuple)}
            fe = formation_error(self.sc, self.plan, positions, max(t_form or 0.0, 0.0))
            if self._live is not None:
                if time.monotonic() - self._last_draw > 0.25:
                    self._last_draw = time.monotonic()
                    self._live.update(self._table(what, now, t_form, statuses, positions, fe))
            elif what != self._last_what or now - self._last_plain >= 5.0:
                self._last_what, self._last_plain = what, now
                phases = " ".join(f"{i}:{statuses.get(i, {}).get('phase', '?')}" for i in self.sc.ids)
                clock = f"t_form {t_form:6.1f}/{self.sc.duration:g} s" if t_form is not None else "pre-flight"
                fe_s = f" formation error {fe:.3f} m" if fe is not None else ""
                self.line(f"[{now - getattr(fleet, 'epoch', 0.0):7.1f} s] {clock}  {what}  {phases}{fe_s}")

        return update

    def _table(self, what, now, t_form, statuses, positions, fe):
        from rich.console import Group
        from rich.progress_bar import ProgressBar
        from rich.table import Table

        tab = Table(title=f"{self.sc.name}: {what}", expand=False)
        for col in ("vehicle", "role", "phase", "x", "y", "z", "tracking err", "failsafe"):
            tab.add_column(col, justify="right")
        for v in self.sc.vehicles:
            st = statuses.get(v.id, {})
            p = positions.get(v.id)
            err = "-"
            if p is not None and t_form is not None:
                pd = self.plan.desired(v.id, max(t_form, 0.0))[0]
                err = f"{math.dist(p, pd):.3f}"
            tab.add_row(str(v.id), v.role, str(st.get("phase", "?")),
                        *(f"{x:.2f}" for x in (p or (math.nan,) * 3)), err, str(st.get("failsafe") or ""))
        frac = 0.0 if t_form is None else min(max(t_form / self.sc.duration, 0.0), 1.0)
        head = (f"formation time {t_form:.1f} / {self.sc.duration:g} s" if t_form is not None else "pre-flight")
        head += f"   formation error {fe:.3f} m" if fe is not None else ""
        return Group(head, ProgressBar(total=1.0, completed=frac, width=60), tab)

    def _say_later(self) -> None:
        while self._later:
            self.line(self._later.pop(0))

    def close(self) -> None:
        self._say_later()  # nothing said from a handler is lost, however soon the run ends after it
        if self._live is not None:
            self._live.stop()
            self._live = None
