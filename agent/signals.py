"""Stop on SIGINT / SIGTERM without a lock in the handler: what the fleet's long-running processes ask of a signal.

A Python signal handler runs in the main thread between two bytecodes, and it can run again inside itself: a
signal that arrives while the handler of the previous one runs interrupts it. Signals do come in bursts here.
One kill of the launcher sends each child several SIGTERMs, because PR_SET_PDEATHSIG fires once per thread of the
dying parent that the child is passed on to (a parent with 15 threads gave 3); a Ctrl-C pressed twice is another.
A handler that takes a lock then waits for the lock its own outer call holds, forever. `threading.Event.set()`
takes one: an agent hung that way after the launcher's SIGKILL, its main thread in three nested `Event.set`
calls (py-spy; docs/RELIABILITY.md). So the handler only appends to a list, which takes no lock, and the process
polls the predicate it is given (every control period for an agent).
"""

from __future__ import annotations

import signal
from collections.abc import Callable


def stop_on_signals(*signums: int) -> Callable[[], bool]:
    """Install handlers for `signums` (default SIGINT and SIGTERM) in the calling (main) thread; returns a
    predicate that is true once any of them has arrived."""
    received: list[int] = []

    def on_signal(signum, frame) -> None:
        received.append(signum)

    for s in signums or (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    return lambda: bool(received)
