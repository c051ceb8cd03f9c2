"""agent.signals: the stop handler of the agent, recorder and routers survives its own re-entry.

The storm: a SIGALRM every 20 us (setitimer) for 0.5 s, so that signals land inside the handler too, as a burst of
PDEATHSIGs from a dying launcher did (an agent hung in three nested `threading.Event.set` calls). Each storm runs
in a fresh interpreter with a faulthandler watchdog, so a hang ends it (exit 1) instead of the test run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STORM = """
import faulthandler, signal, threading, time
faulthandler.dump_traceback_later(5.0, exit=True)  # a deadlock ends here, with exit 1
{install}
signal.setitimer(signal.ITIMER_REAL, 2e-5, 2e-5)
t_end = time.monotonic() + 0.5
while time.monotonic() < t_end:
    time.sleep(0.001)
signal.setitimer(signal.ITIMER_REAL, 0.0, 0.0)
faulthandler.cancel_dump_traceback_later()
print("stopped", stopped())
"""


def _storm(install: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", STORM.format(install=install)], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)


def test_the_stop_handler_survives_a_storm_of_signals_inside_itself():
    r = _storm("from agent.signals import stop_on_signals\nstopped = stop_on_signals(signal.SIGALRM)")
    assert r.returncode == 0 and r.stdout.strip() == "stopped True", (r.returncode, r.stdout, r.stderr[-2000:])


def test_the_storm_does_break_a_handler_that_takes_a_lock():
    """The control: the handler the agent had (threading.Event.set) does not live through the same storm, so the
    test above is one that the old agent fails."""
    r = _storm("ev = threading.Event()\nsignal.signal(signal.SIGALRM, lambda s, f: ev.set())\nstopped = ev.is_set")
    assert r.returncode != 0 and "stopped True" not in r.stdout, (r.returncode, r.stdout, r.stderr[-2000:])


def test_stop_on_signals_defaults_to_sigint_and_sigterm():
    code = ("import os, signal\nfrom agent.signals import stop_on_signals\nstopped = stop_on_signals()\n"
            "before = stopped()\nos.kill(os.getpid(), signal.SIGTERM)\nprint(before, stopped(), "
            "signal.getsignal(signal.SIGINT) is signal.getsignal(signal.SIGTERM))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and r.stdout.split() == ["False", "True", "True"], (r.stdout, r.stderr)
