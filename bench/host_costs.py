"""What this host charges for the three things a real-time agent does besides computing, in us (median of 5).

`bench.agent` reports them as `host_us`, beside its `tick_cpu_us`, so that an agent's CPU figure on one machine can
be read against another's (a companion computer, a quicker VM):
- "syscall": one trivial system call (`os.getppid`), the floor of every socket call;
- "udp_send_recv": one 44-byte datagram (an ATTITUDE_QUATERNION) sent and read back on a loopback UDP socket pair,
  non-blocking: the MAVLink link's `sendto` and `recvfrom` without the other process;
- "thread_wake": one hand-over between two Python threads (half a `threading.Event` ping-pong round trip): what a
  parent's state costs to reach the agent's pump thread, and that thread the GIL, before any of its code runs;
- "udp_read_after_sleep_polled" / "_eagain": the thread CPU of reading the one datagram waiting after 20 ms asleep
  (a 50 Hz tick's gap), through the agent's `UdpIn.recv` (poll(0) before each read) / by reading until
  BlockingIOError (what the agent and the sim did until the thirteenth pass): the cold price of the link's read,
  and of the raise; "udp_read_nothing_after_sleep_*" the same with nothing waiting (a sim's outer tick between
  two setpoints).
On the development VM (a nested paravirtualised guest) the last is 25 us warm: a 3-parent agent pays it three
times per tick, and its Zenoh threads more (docs/PERFORMANCE-HISTORY.md, "What the tenth pass measured").
"""

from __future__ import annotations

import os
import socket
import statistics
import threading
import time

from agent.mavlink_transport import UdpIn


def median_us(fn, n: int, reps: int) -> float:
    """us per call of fn(n)'s n calls: the median over `reps` runs (bench.agent's micro-benchmarks too)."""
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn(n)
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return round(statistics.median(runs), 2)


def _syscall(n: int) -> None:
    getppid = os.getppid
    for _ in range(n):
        getppid()


def _udp_pair():
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    return tx, rx


def _udp_send_recv(tx, rx):
    data, addr, send, recv = b"\xfd" * 44, rx.getsockname(), tx.sendto, rx.recvfrom

    def run(n: int) -> None:
        for _ in range(n):
            send(data, addr)
            recv(2048)

    return run


def _thread_wake(n: int) -> None:
    """n hand-overs: n // 2 round trips between this thread and a peer, each woken by the other's Event."""
    ping, pong = threading.Event(), threading.Event()
    rounds = max(1, n // 2)

    def peer() -> None:
        for _ in range(rounds):
            ping.wait()
            ping.clear()
            pong.set()

    t = threading.Thread(target=peer, name="wake-peer")
    t.start()
    for _ in range(rounds):
        ping.set()
        pong.wait()
        pong.clear()
    t.join()


def _until_eagain(sock) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recvfrom(2048)[0])
        except BlockingIOError:
            return out


def read_after_sleep_us(n: int, gap_s: float = 0.02) -> dict[str, float]:
    """Median thread CPU (us) of a read after gap_s asleep, with one datagram waiting and with none: polled (the
    agent's UdpIn.recv) and until BlockingIOError, n samples of each, alternated."""
    link = UdpIn("127.0.0.1", 0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr, data = ("127.0.0.1", link.port), b"\xfd" * 96  # a LOCAL_POSITION_NED and an ATTITUDE_QUATERNION
    reads = {"polled": link.recv, "eagain": lambda: _until_eagain(link.sock)}
    cpu_ns: dict[str, list[int]] = {}
    try:
        for _ in range(n):
            for waiting, case in ((1, "udp_read_after_sleep_"), (0, "udp_read_nothing_after_sleep_")):
                for name, read in reads.items():
                    if waiting:
                        tx.sendto(data, addr)
                    time.sleep(gap_s)
                    c0 = time.thread_time_ns()
                    got = read()
                    cpu_ns.setdefault(case + name, []).append(time.thread_time_ns() - c0)
                    if len(got) != waiting:
                        raise RuntimeError(f"read {len(got)} datagrams, expected {waiting}")
    finally:
        tx.close()
        link.close()
    return {k: round(statistics.median(v) / 1e3, 2) for k, v in cpu_ns.items()}


def host_costs(scale: float = 1.0, reps: int = 5) -> dict:
    """us per syscall, per loopback datagram sent and read, per thread hand-over (medians of `reps` loops), and
    per datagram read after a tick's sleep."""
    tx, rx = _udp_pair()
    try:
        return {"syscall": median_us(_syscall, max(10, int(20_000 * scale)), reps),
                "udp_send_recv": median_us(_udp_send_recv(tx, rx), max(10, int(5_000 * scale)), reps),
                "thread_wake": median_us(_thread_wake, max(10, int(4_000 * scale)), reps),
                **read_after_sleep_us(max(5, int(40 * scale)))}
    finally:
        tx.close()
        rx.close()
