"""Byte transports for the MAVLink link: a duck type `send(data: bytes)` / `recv() -> list[bytes]`.

`recv` never blocks: it returns every pending datagram (or stream chunk; the MAVLink parser re-frames).
URLs (`--mavlink`, scenario `vehicles.mavlink`):
  udpin:HOST:PORT    listen; reply to whoever sent last (PX4's offboard API: the autopilot sends first).
                     Default for vehicle i: udpin:0.0.0.0:(14540 + i - 1). `udp:` is the same.
  udpout:HOST:PORT   send to HOST:PORT from an ephemeral port, accept answers from it.
  tcp:HOST:PORT      connect as a client (PX4 SITL's TCP port, mavlink-router).
  /dev/ttyACM0:921600 or serial:/dev/ttyACM0:921600   a serial port (pyserial, imported only here).
  memory pairs come from `memory_pair()` (the lockstep mode and tests).
"""

from __future__ import annotations

import select
import socket
from collections import deque

MAX_DATAGRAM = 65535


def default_url(vid: int) -> str:
    return f"udpin:0.0.0.0:{14540 + vid - 1}"


def _host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"MAVLink URL {url!r}: expected HOST:PORT")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"MAVLink URL {url!r}: port {p} out of range")
    return host.strip("[]"), p


class UdpIn:
    def __init__(self, host: str, port: int):
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.peer: tuple | None = None
        self._watch()

    def _watch(self) -> None:
        self._pending = select.poll()
        self._pending.register(self.sock, select.POLLIN)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(data, self.peer)
            except OSError:  # peer gone (ICMP unreachable): the heartbeat timeout reports it
                pass

    def recv(self) -> list[bytes]:
        # Asks poll(0) before each read rather than reading until BlockingIOError: the loop reads once a tick,
        # after sleeping, and then the raise that ends a read loop costs ~15 us more than the poll, ~30-40 us with
        # nothing waiting (bench/host_costs.py, `udp_read_*after_sleep_*`).
        out = []
        pending = self._pending.poll
        while True:
            events = pending(0)
            if not events or not events[0][1] & select.POLLIN:  # nothing to read (or only an error, or closed)
                return out
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ECONNREFUSED reported on a UDP socket: consumed by this read, go on
                continue
            self.peer = addr
            out.append(data)

    def close(self) -> None:
        self._pending = select.poll()  # watches nothing: a read after close is [], even once the fd number is reused
        self.sock.close()


class UdpOut(UdpIn):
    def __init__(self, host: str, port: int):
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer = (host, port)
        self._fixed = self.peer
        self._watch()

    def recv(self) -> list[bytes]:
        out = super().recv()
        self.peer = self._fixed
        return out


class TcpClient:
    def __init__(self, host: str, port: int, timeout_s: float = 2.0):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)

    def send(self, data: bytes) -> None:
        try:
            self.sock.send(data)  # a full kernel buffer drops the message, like UDP: never block the loop
        except (BlockingIOError, InterruptedError, OSError):
            pass

    def recv(self) -> list[bytes]:
        out = []
        while True:
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out
            if not data:
                return out
            out.append(data)

    def close(self) -> None:
        self.sock.close()


class SerialPort:
    def __init__(self, device: str, baud: int):
        try:
            import serial  # pyserial: only needed on a companion computer
        except ImportError:
            raise OSError("serial MAVLink needs pyserial (pip install pyserial)") from None

        self.port = serial.Serial(device, baud, timeout=0, write_timeout=0)

    def send(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except Exception:  # write timeout / buffer full: drop, never block
            pass

    def recv(self) -> list[bytes]:
        n = self.port.in_waiting
        return [self.port.read(n)] if n else []

    def close(self) -> None:
        self.port.close()


class MemoryTransport:
    """One end of an in-process byte pipe (datagram semantics)."""

    def __init__(self) -> None:
        self.inbox: deque[bytes] = deque()
        self.other: MemoryTransport | None = None
        self.closed = False

    def send(self, data: bytes) -> None:
        if self.other is not None and not self.closed and not self.other.closed:
            self.other.inbox.append(bytes(data))

    def recv(self) -> list[bytes]:
        out = []
        q = self.inbox
        while q:
            out.append(q.popleft())
        return out

    def close(self) -> None:
        self.closed = True


def memory_pair() -> tuple[MemoryTransport, MemoryTransport]:
    """(agent end, autopilot end): bytes sent on one are received on the other."""
    a, b = MemoryTransport(), MemoryTransport()
    a.other, b.other = b, a
    return a, b


def open_transport(url: str):
    """Open a transport from a URL. ValueError for a malformed URL, OSError when it cannot be opened."""
    scheme, sep, rest = url.partition(":")
    if scheme in ("udpin", "udp"):
        return UdpIn(*_host_port(rest, url))
    if scheme == "udpout":
        return UdpOut(*_host_port(rest, url))
    if scheme == "tcp":
        return TcpClient(*_host_port(rest, url))
    if scheme == "serial":
        url = rest
    if url.startswith("/dev/") or url.upper().startswith("COM"):
        dev, sep, baud = url.rpartition(":")
        if not sep:
            dev, baud = url, "57600"
        try:
            return SerialPort(dev, int(baud))
        except ValueError:
            raise ValueError(f"MAVLink URL {url!r}: baud {baud!r} is not a number") from None
    raise ValueError(f"MAVLink URL {url!r}: expected udpin:, udpout:, tcp: or a serial device")
