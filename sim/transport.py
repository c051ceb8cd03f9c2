"""Transports for a Link: a UDP socket (the process) and an in-memory pipe (tests, lockstep mode).

Duck type: `send(data: bytes) -> None`, `recv() -> list[bytes]` (non-blocking, all pending datagrams); a
transport that knows when each datagram arrived also keeps `arrivals_wall_s`, aligned with recv()'s last list.
"""

from __future__ import annotations

import socket
import struct
import time
from collections import deque

_TS = struct.Struct("@qq")  # struct timespec: the kernel's receive time of a datagram (SO_TIMESTAMPNS)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_ANC_SIZE = socket.CMSG_SPACE(_TS.size)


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
        # The kernel stamps each datagram as it arrives: a process that was starved reads them late, and the
        # offboard-loss timer must run from when a setpoint came, as PX4's receiver, which is never starved,
        # would see it (sim.autopilot.SimAutopilot.input_time).
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            pass  # no kernel stamps: the read time stands in (time.time() below)
        self.remote = remote
        self.send_errors = 0
        self.arrivals_wall_s: list[float] = []

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
        except OSError:
            # Nobody listening yet (ICMP port unreachable) is normal before the client starts.
            self.send_errors += 1

    def recv(self) -> list[bytes]:
        out, arrivals = [], []
        self.arrivals_wall_s = arrivals
        while True:
            try:
                data, anc, _flags, _addr = self.sock.recvmsg(65535, _ANC_SIZE)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                # A previous sendto's ICMP error surfaces here on Linux; skip it.
                continue
            t = None
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(cdata) >= _TS.size:
                    sec, nsec = _TS.unpack_from(cdata)
                    t = sec + nsec * 1e-9
            out.append(data)
            arrivals.append(time.time() if t is None else t)

    def close(self) -> None:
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
