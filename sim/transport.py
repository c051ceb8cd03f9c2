"""Transports for a Link: a UDP socket (the process) and an in-memory pipe (tests, lockstep mode).

Duck type: `send(data: bytes) -> None`, `recv() -> list[bytes]` (non-blocking, all pending datagrams).
"""

from __future__ import annotations

import select
import socket
from collections import deque


def parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    p = int(port)
    if not 0 <= p <= 65535:
        raise ValueError(f"port out of range in {text!r}")
    return host, p


class UdpTransport:
    """Bound UDP socket that sends every datagram to one remote address (PX4 SITL style)."""

    def __init__(self, bind: tuple[str, int], remote: tuple[str, int]):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.remote = remote
        self.send_errors = 0
        self._pending = select.poll()
        self._pending.register(self.sock, select.POLLIN)

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
        except OSError:
            # Nobody listening yet (ICMP port unreachable) is normal before the client starts.
            self.send_errors += 1

    def recv(self) -> list[bytes]:
        # poll(0) before each read, not a read until BlockingIOError: the loop reads at every outer tick (100 Hz),
        # often with nothing waiting, and after a sleep the raise costs ~30-40 us more than the poll then
        # (bench/host_costs.py, `udp_read_nothing_after_sleep_*`).
        out = []
        pending = self._pending.poll
        while True:
            events = pending(0)
            if not events or not events[0][1] & select.POLLIN:  # nothing to read (or only an error, or closed)
                return out
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                # A previous sendto's ICMP error surfaces here on Linux; skip it.
                continue
            out.append(data)

    def close(self) -> None:
        self._pending = select.poll()  # watches nothing: a read after close is [], even once the fd number is reused
        self.sock.close()


class MemoryTransport:
    """One end of an in-memory datagram pipe; `pair()` gives both ends."""

    def __init__(self):
        self.inbox: deque[bytes] = deque()
        self.peer: MemoryTransport | None = None

    @staticmethod
    def pair() -> tuple[MemoryTransport, MemoryTransport]:
        a, b = MemoryTransport(), MemoryTransport()
        a.peer, b.peer = b, a
        return a, b

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            self.peer.inbox.append(bytes(data))

    def recv(self) -> list[bytes]:
        out = list(self.inbox)
        self.inbox.clear()
        return out
