"""The operator's view of a fleet over Zenoh: latest status and state of every vehicle, and command broadcasts.

Used by `formation launch` (multi-process mode) to sequence a run, and by `formation cmd`. Callbacks only
store the newest decoded message per vehicle (never block in a Zenoh callback).
"""

from __future__ import annotations

import math
import threading
import uuid

import msgpack

from agent import wire
from agent.bus import cmd_key, vid_from_key, zenoh_config


class Operator:
    """One Zenoh session watching `formation/<fleet>/vehicle/*/{status,state}` and publishing on `cmd`."""

    def __init__(self, fleet: str, clock, network=None, zenoh_file: str | None = None, watch_states: bool = True):
        import zenoh

        self.fleet, self.clock = fleet, clock
        self._lock = threading.Lock()
        self.statuses: dict[int, dict] = {}
        self.states: dict[int, dict] = {}
        self._session = zenoh.open(zenoh_config(network, zenoh_file))
        try:
            self._pub = self._session.declare_publisher(
                cmd_key(fleet), congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE, priority=zenoh.Priority.INTERACTIVE_HIGH)
            self._subs = [self._session.declare_subscriber(f"formation/{fleet}/vehicle/*/status", self._on_status)]
            if watch_states:
                self._subs.append(self._session.declare_subscriber(f"formation/{fleet}/vehicle/*/state",
                                                                   self._on_state))
        except Exception:
            self._session.close()
            raise

    def _on_status(self, sample) -> None:
        m = wire.decode_status(sample.payload.to_bytes())
        if m is not None and m["id"] == vid_from_key(str(sample.key_expr)):
            with self._lock:
                # Keep the newest: an urgent status (express, higher priority) can overtake an older DATA one.
                prev = self.statuses.get(m["id"])
                if prev is None or not (wire.status_t(m) or -math.inf) < (wire.status_t(prev) or -math.inf):
                    self.statuses[m["id"]] = m

    def _on_state(self, sample) -> None:
        try:
            m = msgpack.unpackb(sample.payload.to_bytes())
        except Exception:
            return
        vid = vid_from_key(str(sample.key_expr))
        if isinstance(m, dict) and vid is not None:
            with self._lock:
                self.states[vid] = m

    def snapshot(self) -> tuple[dict[int, dict], dict[int, dict]]:
        with self._lock:
            return dict(self.statuses), dict(self.states)

    def matching(self) -> bool:
        """True once at least one agent subscribes to the command key."""
        return bool(self._pub.matching_status.matching)

    def send(self, cmd: str, **fields) -> wire.Command:
        c = wire.Command(cmd, fields.pop("cid", None) or uuid.uuid4().hex[:12], self.clock.now(), **fields)
        self.resend(c)
        return c

    def resend(self, c: wire.Command) -> None:
        self._pub.put(wire.encode_command(c))

    def close(self) -> None:
        try:
            for s in self._subs:
                s.undeclare()
            self._pub.undeclare()
        finally:
            self._session.close()

    def __enter__(self) -> Operator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
