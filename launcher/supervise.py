"""Child processes of a run: own process groups, no orphans, and an orderly stop.

Each child gets its own session (so a terminal's Ctrl-C reaches only the launcher, which lands the fleet
first) and PR_SET_PDEATHSIG = SIGTERM (so a launcher killed with SIGKILL still takes its children with it:
the kernel signals them the moment it dies). Stopping escalates SIGINT -> SIGTERM -> SIGKILL per process
group with timeouts.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

PR_SET_PDEATHSIG = 1


def set_parent_death_signal(sig: int) -> None:
    """Ask the kernel to send `sig` to this process when its parent dies, even by SIGKILL (Linux
    PR_SET_PDEATHSIG); elsewhere nothing happens."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _child_preexec(parent_pid: int, cpus: frozenset[int] | None = None, death_signal: int = signal.SIGTERM,
                   nice: int | None = None):
    """preexec_fn: ask the kernel to send death_signal to this child when the launcher dies (and close the race);
    with cpus, confine the child to them before it starts (every thread it makes inherits that); with nice, give
    it that priority (see Supervisor.spawn)."""

    def hook():
        if cpus:
            os.sched_setaffinity(0, cpus)
        if nice is not None:
            _set_nice(nice)
        set_parent_death_signal(death_signal)
        if os.getppid() != parent_pid:  # the launcher died before prctl took effect
            os._exit(1)

    return hook


def dies_with_this_process(death_signal: int = signal.SIGTERM):
    """preexec_fn for a child started outside a Supervisor (a benchmark's sim and agent): the kernel sends it
    death_signal when this process dies, even by SIGKILL, so that a benchmark killed mid-run (by `bench.matrix`'s
    timeout, or by hand) leaves nothing running."""
    return _child_preexec(os.getpid(), death_signal=death_signal)


def _set_nice(nice: int) -> None:
    """This process's priority, in the child between fork and exec (its own session by then). Two levels: the
    thread's nice (inherited by every thread it starts), which weighs against the threads of its own scheduling
    group, and, with the kernel's autogroups on, its session's group's nice (/proc/self/autogroup), which is
    what weighs against the other sessions: every other child of the launcher is one. Raising a priority needs
    root (CAP_SYS_NICE); without it the child runs at the default, as it would have."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError:
        return
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:
        pass


@dataclass
class Child:
    name: str
    popen: subprocess.Popen
    log_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class Supervisor:
    """Starts and stops the processes of one run. Use as a context manager: leaving it stops everything."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.children: list[Child] = []

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None,
              cpus: frozenset[int] | None = None, death_signal: int = signal.SIGTERM,
              nice: int | None = None) -> Child:
        """Start argv in its own session with its output in `<name>.log`; cpus confines it, death_signal is what
        it gets when this process dies, nice its priority (thread and session group; needs root to raise)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "ab") as log:
            popen = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                env={**os.environ, **(env or {})}, start_new_session=True,
                preexec_fn=_child_preexec(os.getpid(), cpus, death_signal, nice),
            )
        child = Child(name, popen, log_path)
        self.children.append(child)
        return child

    def exited(self) -> list[Child]:
        return [c for c in self.children if not c.alive()]

    def stop(self, children: list[Child] | None = None, int_s: float = 3.0, term_s: float = 2.0) -> None:
        """SIGINT, then SIGTERM, then SIGKILL, each group given its timeout to go."""
        group = [c for c in (self.children if children is None else children) if c.alive()]
        for sig, wait_s in ((signal.SIGINT, int_s), (signal.SIGTERM, term_s), (signal.SIGKILL, 2.0)):
            group = [c for c in group if c.alive()]
            if not group:
                break
            for c in group:
                c.signal_group(sig)
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and any(c.alive() for c in group):
                time.sleep(0.02)
        for c in self.children if children is None else children:
            if c.alive():
                c.signal_group(signal.SIGKILL)
            try:
                c.popen.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def tail(path: Path, lines: int = 1) -> str:
    """The last lines of a child's log, for one-line error messages."""
    try:
        text = Path(path).read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])
