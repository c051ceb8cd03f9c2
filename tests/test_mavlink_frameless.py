"""The lockstep's frameless MAVLink pipes (sim/transport.py's MemoryTransport with `frameless`): the control-rate
messages cross as packed payloads, and each link reads them as it reads the frames they replace - the same values,
the same counters - while anything a link must not take unframed (signing, a message without a values handler,
an unknown id) is framed and judged by pymavlink as on a socket. The whole-fleet check, that a frameless lockstep
flies the framed one's flight to the bit, is in tests/test_inproc_workers.py."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from agent.clock import ManualClock
from agent.mavlink_link import MavlinkLink
from sim.link import Link
from sim.transport import MemoryTransport

LPN, AQ = mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_attitude_quaternion_message
SAT = mavlink.MAVLink_set_attitude_target_message


def _pair(frameless: bool):
    sim_end, agent_end = MemoryTransport.pair(frameless)
    link = Link(sim_end, 7)
    agent = MavlinkLink(agent_end, ManualClock(100.0), sysid=7)
    return link, agent, sim_end, agent_end


def _telemetry(link: Link) -> None:
    """A heartbeat (pymavlink-framed on either pipe), then the two control-rate streams from their payloads."""
    link.send(mavlink.MAVLink_heartbeat_message(2, 12, 0x81, 6 << 16 | 4, 4, 3))
    link.send_payload(LPN.id, LPN.crc_extra, LPN.unpacker.pack(1234, 1.25, -2.5, -3.0, 0.125, 0.0, -0.5))
    link.send_payload(AQ.id, AQ.crc_extra, AQ.unpacker.pack(1234, 0.6, 0.0, 0.8, 0.0, 0.1, 0.2, 0.3, 0, 0, 0, 0))


def test_telemetry_reaches_the_agent_the_same_unframed_or_framed():
    seen = {}
    for frameless in (False, True):
        link, agent, _, agent_end = _pair(frameless)
        link.batch = True  # as SimAutopilot sets it: a frameless pipe sends each message in its place anyway
        _telemetry(link)
        link.flush()
        kinds = [type(x).__name__ for x in agent_end.inbox]
        agent.poll(100.0)
        seen[frameless] = (kinds, agent.p_world, agent.v_world, agent.q_world, agent.rx_messages, agent.armed,
                           link.mav.seq)
    assert seen[False][0] == ["bytes"]  # one batched datagram of three frames
    assert seen[True][0] == ["bytes", "tuple", "tuple"]  # the heartbeat framed, the two streams unframed
    assert seen[True][1:] == seen[False][1:]
    assert seen[True][1] == (-2.5, 1.25, 3.0) and seen[True][4] == 3 and seen[True][6] == 3


def test_a_setpoint_reaches_the_sim_the_same_unframed_or_framed():
    got = {}
    for frameless in (False, True):
        link, agent, sim_end, _ = _pair(frameless)
        agent.target_system, agent.target_component = 7, 1
        assert agent.send_attitude((0.9238795, 0.0, 0.0, 0.3826834), 0.55, 100.5)
        kinds = [type(x).__name__ for x in sim_end.inbox]
        values = []
        add = values.append
        link.pull()
        link.receive_into(lambda lk, m, add=add: add(("message", m.get_type())),
                          {SAT.id: lambda lk, v, add=add: add(("values", v))})
        got[frameless] = (kinds, values, link.received, link.mav.total_packets_received)
    assert got[False][0] == ["bytes"] and got[True][0] == ["tuple"]
    assert got[True][1:] == got[False][1:]
    (kind, v), = got[True][1]
    assert kind == "values" and v[0] == 500 and abs(v[8] - 0.55) < 1e-7  # time_boot_ms, thrust (float32)


def test_without_a_values_handler_an_unframed_message_is_the_message_pymavlink_parses():
    refs = {}
    for frameless in (False, True):
        link, agent, sim_end, _ = _pair(frameless)
        agent.target_system, agent.target_component = 7, 1
        agent.send_attitude((1.0, 0.0, 0.0, 0.0), 0.4, 100.5)
        (m,) = link.receive()  # no values handlers: a pymavlink message object
        refs[frameless] = (m.get_type(), m.get_srcSystem(), m.get_seq(), m.q, m.thrust, bytes(m.get_msgbuf()))
    assert refs[True] == refs[False]


def test_a_link_that_checks_signatures_refuses_an_unframed_message_as_it_refuses_an_unsigned_frame():
    for frameless in (False, True):
        link, agent, _, _ = _pair(frameless)
        link.mav.signing.secret_key = bytes(32)
        link.mav.signing.allow_unsigned_callback = lambda mav, msg_id: False
        agent.target_system, agent.target_component = 7, 1
        agent.send_attitude((1.0, 0.0, 0.0, 0.0), 0.4, 100.5)
        assert link.receive() == [] and link.bad == 1, frameless


def test_an_unknown_message_id_is_counted_not_raised():
    link, agent, sim_end, agent_end = _pair(True)
    agent_end.inbox.append((987654, 7, 1, 0, b"\x01\x02"))
    agent.poll(100.0)
    assert agent.rx_errors == 1 and agent.rx_messages == 0
    sim_end.inbox.clear()  # the agent's heartbeat
    sim_end.inbox.append((987654, 7, 191, 0, b"\x01\x02"))
    assert link.receive() == [] and link.bad == 1


def test_a_datagram_pipe_refuses_an_unframed_message():
    a, _ = MemoryTransport.pair()
    with pytest.raises(TypeError, match="datagrams only"):
        a.send_message(LPN.id, 1, 1, 0, bytes(28))
