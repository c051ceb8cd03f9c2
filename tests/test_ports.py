"""sim.ports: the ports handed to a sim or a router are below the ephemeral range, distinct, and really free."""

from __future__ import annotations

import socket

from sim import ports


def test_ports_are_below_the_ephemeral_range_distinct_and_bindable():
    low = ports.ephemeral_low()
    got = [ports.free_udp_port() for _ in range(50)]
    assert len(set(got)) == 50
    assert all(ports.LOWEST <= p < low for p in got)
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        p = ports.free_port(kind)
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", p))  # free indeed


def test_a_port_in_use_is_skipped(monkeypatch):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        busy = taken.getsockname()[1]
        # Make the next candidate a port that is bound: it must be passed over, not returned.
        monkeypatch.setattr(ports, "LOWEST", busy)
        monkeypatch.setattr(ports, "ephemeral_low", lambda: busy + 2000)
        monkeypatch.setitem(ports._next, socket.SOCK_DGRAM, busy)
        p = ports.free_udp_port()
        assert p != busy and busy < p < busy + 2000


def test_without_room_below_the_range_the_os_picks(monkeypatch):
    monkeypatch.setattr(ports, "ephemeral_low", lambda: ports.LOWEST + 10)
    p = ports.free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", p))


def test_an_unreadable_range_reads_as_linux_default(tmp_path):
    bad = tmp_path / "range"
    bad.write_text("garbage\n")
    assert ports.ephemeral_low(str(bad)) == 32768 and ports.ephemeral_low(str(tmp_path / "none")) == 32768
    assert ports.ephemeral_low() >= 1024  # this machine's, read from /proc
