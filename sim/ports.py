"""Local ports that stay free until their user binds them: below the kernel's ephemeral range.

A port the OS picks for a socket bound to port 0 lies in the ephemeral range (Linux: 32768-60999), where the
kernel also picks the source port of every other socket bound to 0 and of every outgoing TCP connection: a
Zenoh session, an agent's MAVLink socket. Between the pick and the bind that wants the port (a sim or a router
started moments later), one of those can take it, and the bind fails with "Address already in use" (seen once in
a test fleet). A port below the range can only be taken by a process that asks for that very number.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

LOWEST = 21000  # above the launcher's MAVLink ports (14540+ with offsets; bench.scale's 19540+)
_next: dict[int, int] = {}  # socket type -> next port to try in this process


def ephemeral_low(path: str = "/proc/sys/net/ipv4/ip_local_port_range") -> int:
    """The first port of the kernel's ephemeral range (32768 where it cannot be read)."""
    try:
        return int(Path(path).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 free right now for `kind` (UDP by default, socket.SOCK_STREAM for TCP), below the
    ephemeral range; successive calls in one process give different ports. Where the range leaves no room below
    it, the OS's pick."""
    high = ephemeral_low()
    if high - LOWEST < 1000:
        return _os_pick(kind)
    span = high - LOWEST
    # Start where another process (a test beside a benchmark) is unlikely to: at a point set by the pid.
    port = _next.get(kind, LOWEST + (os.getpid() * 7919) % span)
    for _ in range(span):
        if port >= high:
            port = LOWEST
        candidate, port = port, port + 1
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", candidate))
            except OSError:
                continue
        _next[kind] = port
        return candidate
    return _os_pick(kind)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1, free until it is bound (`free_port`)."""
    return free_port(socket.SOCK_DGRAM)


def _os_pick(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
