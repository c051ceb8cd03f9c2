"""Transports for a Link: a UDP socket (the process) and an in-memory pipe (tests, lockstep mode).

Duck type: `send(data: bytes) -> None`, `recv() -> list[bytes]` (non-blocking, all pending datagrams), and
optionally `recv_timed() -> list[(arrival, bytes)]`: each datagram with the wall-clock time (Unix seconds) at which
it arrived, or None where the transport cannot tell. A transport whose `stamps_arrivals` is true stamps every
datagram, so its reader may read late and still act on each datagram as of its arrival (sim.main.run_many).

A frameless pipe (`frameless` true: the lockstep's MemoryTransport) also carries MAVLink messages without their
framing: `send_message(msg_id, system, component, seq, payload)` queues the tuple, `recv` gives it in its place
among the datagrams. The payload is the message's packed payload at full length (MAVLink's wire encoding of its
fields: float32 stays float32); only the link layer's header, zero truncation and CRC are skipped, which in one
process guard against nothing. Both ends are this project's links, each with its own codec (sim/link.py,
agent/mavlink_link.py); anything that must be framed (signing) is framed.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import sys
from collections import deque

# Linux's SO_TIMESTAMPNS (and its control message, SCM_TIMESTAMPNS, the same number), which Python does not name:
# the kernel stamps each datagram with CLOCK_REALTIME as it arrives, a struct timespec beside it in recvmsg. (For a
# moment after the first socket of the machine asks, the kernel has not yet turned its stamps on and gives a
# datagram the time of its read instead: such a datagram acts as late as it is read, as every datagram once did.)
_SO_TIMESTAMPNS = 35
# The machines where it is 35 (asm-generic's number); a few other architectures number their options otherwise.
_STAMP_MACHINES = frozenset(("x86_64", "i686", "i386", "aarch64", "arm64", "armv7l", "armv6l", "riscv64"))
_TIMESPEC = struct.Struct("@qq")
_ANC_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)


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
        self.stamps_arrivals = False
        if sys.platform.startswith("linux") and os.uname().machine in _STAMP_MACHINES:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.stamps_arrivals = True
            except OSError:
                pass  # without the kernel's stamps the simulator reads at every outer tick, as it used to

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
        except OSError:
            # Nobody listening yet (ICMP port unreachable) is normal before the client starts.
            self.send_errors += 1

    def recv(self) -> list[bytes]:
        return [data for _, data in self.recv_timed()]

    def recv_timed(self) -> list[tuple[float | None, bytes]]:
        """Every pending datagram with its arrival time (Unix seconds, the kernel's stamp; None without one)."""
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
                data, anc, _, _ = self.sock.recvmsg(65535, _ANC_BYTES)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                # A previous sendto's ICMP error surfaces here on Linux; skip it.
                continue
            t = None
            for level, kind, value in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(value) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(value)
                    t = sec + nsec * 1e-9
            out.append((t, data))

    def close(self) -> None:
        self._pending = select.poll()  # watches nothing: a read after close is [], even once the fd number is reused
        self.sock.close()


class MemoryTransport:
    """One end of an in-memory datagram pipe; `pair()` gives both ends. frameless: the pipe also carries unframed
    messages (the module's docstring), as the lockstep's does; off, it carries datagrams only, as a socket does."""

    stamps_arrivals = False  # in lockstep a datagram is read in the step it was sent: no time to tell

    def __init__(self, frameless: bool = False):
        self.inbox: deque[bytes | tuple[int, int, int, int, bytes]] = deque()
        self.peer: MemoryTransport | None = None
        self.frameless = frameless

    @staticmethod
    def pair(frameless: bool = False) -> tuple[MemoryTransport, MemoryTransport]:
        a, b = MemoryTransport(frameless), MemoryTransport(frameless)
        a.peer, b.peer = b, a
        return a, b

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            self.peer.inbox.append(bytes(data))

    def send_message(self, msg_id: int, system: int, component: int, seq: int, payload: bytes) -> None:
        """One MAVLink message unframed (frameless pipes only): payload packed at full length."""
        if not self.frameless:
            raise TypeError("send_message on a pipe that carries datagrams only")
        if self.peer is not None:
            self.peer.inbox.append((msg_id, system, component, seq, payload))

    def recv(self) -> list:
        out = list(self.inbox)
        self.inbox.clear()
        return out

    def recv_timed(self) -> list[tuple[float | None, bytes | tuple]]:
        return [(None, data) for data in self.recv()]
