"""The UDP transports of both ends of the MAVLink seam (the agent's udpin / udpout, the sim's): `recv` returns
every datagram waiting, in order, and [] when none is. They ask poll(0) before each read instead of reading until
BlockingIOError (after a tick's sleep the raise costs more than the poll: bench/host_costs.py). An ICMP
port-unreachable on the socket is neither returned nor a reason to spin; a closed transport returns [], also once
its fd number belongs to another socket."""

from __future__ import annotations

import select
import socket
import threading

import pytest

from agent.mavlink_transport import UdpIn, open_transport
from sim.ports import free_udp_port
from sim.transport import UdpTransport

IP_RECVERR = getattr(socket, "IP_RECVERR", 11)  # Linux's value (<linux/in.h>); Python 3.11 does not name it


def _returns_within(fn, timeout_s: float):
    """fn() run in a daemon thread: its result, or a failure (not a hung test) if it has not returned in time."""
    out = []
    t = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    t.start()
    t.join(timeout_s)
    assert out, f"{fn} did not return within {timeout_s} s"
    return out[0]


def _agent_udpin(dead):
    return UdpIn("127.0.0.1", 0)  # it replies to whoever sent last: aimed at `dead` before the error below


def _agent_udpout(dead):
    t = open_transport(f"udpout:{dead[0]}:{dead[1]}")
    t.send(b"")  # binds its ephemeral port (nothing reported yet: IP_RECVERR is off)
    return t


def _sim(dead):
    return UdpTransport(("127.0.0.1", 0), dead)


@pytest.mark.parametrize("make", [_agent_udpin, _agent_udpout, _sim], ids=["agent udpin", "agent udpout", "sim"])
def test_a_read_takes_every_pending_datagram_in_order_and_an_icmp_error_costs_nothing(make):
    dead = ("127.0.0.1", free_udp_port())  # nobody listens there: below the ephemeral range, it stays free
    t = make(dead)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    here = t.sock.getsockname()
    try:
        assert t.recv() == []
        sent = [bytes([i]) * (10 + i) for i in range(5)]
        for d in sent:  # UDP on loopback: queued at the receiver by the time sendto returns
            peer.sendto(d, here)
        assert t.recv() == sent
        assert t.recv() == []
        t.sock.setsockopt(socket.IPPROTO_IP, IP_RECVERR, 1)  # report ICMP errors on this unconnected socket
        if type(t) is UdpIn:
            t.peer = dead  # the last sender's address, as if it had gone since
        t.send(b"into the void")  # to the dead port: loopback answers at once, port unreachable
        assert t._pending.poll(0) == [(t.sock.fileno(), select.POLLERR)]
        assert t.recv() == []  # the error alone: nothing, at once
        peer.sendto(b"after the error", here)
        assert t.recv() == [b"after the error"]
        assert t.recv() == []
    finally:
        peer.close()
        t.close()
    assert t.recv() == []
    # The closed socket's fd number goes to the next socket opened: its datagrams are not the closed transport's.
    reuse, sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        reuse.bind(("127.0.0.1", 0))
        sender.sendto(b"for the new socket", reuse.getsockname())
        assert _returns_within(t.recv, 2.0) == []  # a read that polled the reused fd would spin on EBADF
        assert reuse.recv(64) == b"for the new socket"
    finally:
        reuse.close()
        sender.close()
