"""Operator commands on `formation/<fleet>/cmd` (what `formation cmd takeoff|start|land|hold|goto` sends).

`send_command` opens its own Zenoh session, finds the fleet's live agents (liveliness tokens, or the ids
you expect), broadcasts one command with a fresh command id, and collects the acks that agents put in
their status (`ack` = the command id, `ack_result` = "ok" or "ignored: why"). It reports who did not
ack within `timeout_s`. The same command id may be sent twice (agents act on it once), which covers a
subscriber that matched late.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass

from agent import wire
from agent.bus import alive_key, cmd_key, status_key, vid_from_key
from agent.bus import zenoh_config as make_zenoh_config
from agent.clock import clock_from_args

START_IN_S = 3.0  # default lead time of `start`: every agent must have it before formation t = 0


@dataclass(frozen=True)
class CommandResult:
    cid: str
    command: wire.Command
    expected: tuple[int, ...]  # the vehicles that should have acked (alive ones, or `expect`)
    acked: dict[int, str]  # vehicle id -> ack_result
    missing: tuple[int, ...]  # expected but no ack within the timeout

    @property
    def ok(self) -> bool:
        return not self.missing


def make_command(cmd: str, now: float, *, start_in_s: float = START_IN_S, start_t: float | None = None,
                 target=None, duration: float | None = None, to=None) -> wire.Command:
    if cmd not in wire.COMMANDS:
        raise ValueError(f"unknown command {cmd!r}: one of {', '.join(wire.COMMANDS)}")
    if cmd == "start" and start_t is None:
        start_t = now + start_in_s
    if cmd == "goto" and target is None:
        raise ValueError("goto needs a target x,y,z")
    return wire.Command(cmd, uuid.uuid4().hex[:16], now, start_t if cmd == "start" else None,
                        tuple(float(x) for x in target) if target is not None else None, duration,
                        tuple(to) if to is not None else None)


def send_command(fleet: str, cmd: str, *, start_in_s: float = START_IN_S, start_t: float | None = None,
                 target=None, duration: float | None = None, to=None, expect=None, zenoh_config=None,
                 network=None, config_file: str | None = None, clock=None, timeout_s: float = 1.0,
                 discover_s: float = 1.0) -> CommandResult:
    """Broadcast one command and wait up to timeout_s for the acks. Blocking; for tools, not agents.

    expect: vehicle ids that must ack (default: every agent whose liveliness token is seen within
    discover_s). Zenoh config: `zenoh_config` (a zenoh.Config), else `config_file` / `network` as for
    the agents. clock: the run clock (default: FORMATION_SPEED / FORMATION_EPOCH or real time).
    """
    import zenoh

    clock = clock or clock_from_args()
    cfg = zenoh_config if zenoh_config is not None else make_zenoh_config(network, config_file)
    acked: dict[int, str] = {}
    alive: set[int] = set()
    cid_box: list[str] = []
    changed = threading.Condition()

    def on_status(sample) -> None:
        st = wire.decode_status(sample.payload.to_bytes())
        if st is not None and cid_box and st.get("ack") == cid_box[0]:
            with changed:
                acked[st["id"]] = str(st.get("ack_result", ""))
                changed.notify_all()

    def on_alive(sample) -> None:
        vid = vid_from_key(str(sample.key_expr))
        if vid is not None and sample.kind == zenoh.SampleKind.PUT:
            with changed:
                alive.add(vid)
                changed.notify_all()

    with zenoh.open(cfg) as s:
        subs = [s.declare_subscriber(status_key(fleet, "*"), on_status),
                s.liveliness().declare_subscriber(alive_key(fleet, "*"), on_alive, history=True)]
        pub = s.declare_publisher(cmd_key(fleet), congestion_control=zenoh.CongestionControl.BLOCK,
                                  reliability=zenoh.Reliability.RELIABLE)
        try:
            want = set(expect) if expect is not None else None
            deadline = time.monotonic() + discover_s
            with changed:
                while time.monotonic() < deadline:
                    if want is not None and want <= alive and pub.matching_status.matching:
                        break
                    changed.wait(0.02)
            expected = tuple(sorted(want if want is not None else alive))
            if to is not None:
                expected = tuple(v for v in expected if v in set(to))
            command = make_command(cmd, clock.now(), start_in_s=start_in_s, start_t=start_t, target=target,
                                   duration=duration, to=to)
            cid_box.append(command.cid)
            data = wire.encode_command(command)
            pub.put(data)
            t_end = time.monotonic() + timeout_s
            resent = False
            with changed:
                while time.monotonic() < t_end and not set(expected) <= set(acked):
                    if not resent and time.monotonic() > t_end - timeout_s / 2:
                        pub.put(data)  # same cid: agents act once; catches a late match
                        resent = True
                    changed.wait(0.02)
                got = dict(acked)
        finally:
            for x in subs:
                x.undeclare()
            pub.undeclare()
    missing = tuple(v for v in expected if v not in got)
    return CommandResult(command.cid, command, expected, got, missing)
