"""The in-process loopback CAN bus (ulel_sim.hardware.loopback), on its own and under canopen.

The end-to-end bridge + virtual drives tests run on it too (test_bridge_virtual.py, ``bus``).
"""
import logging
import threading
import time

import can
import canopen
import pytest

from ulel_sim.hardware import loopback
from ulel_sim.hardware.loopback import LoopbackBus, connect_network
from ulel_sim.hardware.virtual_drive import unique_channel


@pytest.fixture
def channel():
    ch = unique_channel('ulel-loop')
    yield ch
    assert not loopback.channel_open(ch), 'a bus of the test was left open'


def _pair(ch, **kw):
    a, b = LoopbackBus(ch, **kw), LoopbackBus(ch)
    got_a, got_b = [], []
    a.attach(lambda m: got_a.append((m, threading.get_ident())))
    b.attach(lambda m: got_b.append((m, threading.get_ident())))
    return a, b, got_a, got_b


def test_frame_reaches_the_other_bus_in_the_senders_thread_before_send_returns(channel):
    a, b, got_a, got_b = _pair(channel)
    try:
        a.send(can.Message(arbitration_id=0x80, data=b'', is_extended_id=False))
        a.send(can.Message(arbitration_id=0x201, data=[1, 2, 3], is_extended_id=False))
        assert [m.arbitration_id for m, _ in got_b] == [0x80, 0x201]
        assert all(t == threading.get_ident() for _, t in got_b)
        assert bytes(got_b[1][0].data) == b'\x01\x02\x03' and got_b[1][0].dlc == 3
        assert got_b[1][0].is_rx and got_b[1][0].channel == channel
        assert got_a == []                       # not to its own listeners by default
    finally:
        a.shutdown()
        b.shutdown()


def test_receive_own_messages_and_a_third_bus(channel):
    a, b, got_a, got_b = _pair(channel, receive_own_messages=True)
    c = LoopbackBus(channel)
    got_c = []
    c.attach(got_c.append)
    try:
        a.send(can.Message(arbitration_id=0x181, data=[9], is_extended_id=False))
        assert len(got_a) == len(got_b) == len(got_c) == 1
        assert not got_a[0][0].is_rx and got_b[0][0].is_rx
    finally:
        for x in (a, b, c):
            x.shutdown()


def test_each_receiver_gets_its_own_copy_of_the_data(channel):
    """canopen keeps a received PDO's bytearray and reuses its own for the next frame: a
    later change of the sender's buffer (or of one receiver's copy) shows nowhere else."""
    a, b, _, got_b = _pair(channel)
    c = LoopbackBus(channel)
    got_c = []
    c.attach(got_c.append)
    try:
        buf = bytearray([1, 2, 3, 4])
        a.send(can.Message(arbitration_id=0x201, data=buf, is_extended_id=False))
        buf[0] = 0xFF
        got_c[0].data[1] = 0xEE
        assert bytes(got_b[0][0].data) == b'\x01\x02\x03\x04'
        assert bytes(got_c[0].data) == b'\x01\xee\x03\x04'
    finally:
        for x in (a, b, c):
            x.shutdown()


def test_a_closed_bus_refuses_to_send_and_receives_nothing(channel):
    a, b, _, got_b = _pair(channel)
    b.shutdown()
    a.send(can.Message(arbitration_id=0x80, data=b'', is_extended_id=False))
    assert got_b == []
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x80, data=b'', is_extended_id=False))
    a.shutdown()                                   # idempotent


def test_deliveries_to_one_bus_never_overlap(channel):
    """Senders in several threads: the receiver's listener runs for one frame at a time
    (as a notifier thread would run it), and every frame arrives."""
    rx = LoopbackBus(channel)
    senders = [LoopbackBus(channel) for _ in range(4)]
    inside, overlaps, count = [0], [0], [0]
    lock = threading.Lock()

    def listener(_msg):
        with lock:
            inside[0] += 1
            overlaps[0] += inside[0] > 1
        time.sleep(0)                             # let another sender try to get in
        with lock:
            inside[0] -= 1
            count[0] += 1

    rx.attach(listener)

    def run(bus):
        for i in range(500):
            bus.send(can.Message(arbitration_id=0x100 + i % 16, data=[i % 256],
                                 is_extended_id=False))

    threads = [threading.Thread(target=run, args=(s,)) for s in senders]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert count[0] == 2000 and overlaps[0] == 0, (count, overlaps)
    finally:
        for x in [rx] + senders:
            x.shutdown()


def test_canopen_network_on_loopback_runs_callbacks_and_contains_their_errors(channel, caplog):
    """Through connect_network: a canopen subscriber's callback runs within the peer's send;
    one that raises is logged by canopen and never reaches the sender."""
    net_a, net_b = canopen.Network(), canopen.Network()
    seen = []
    try:
        connect_network(net_a, 'loopback', channel)
        connect_network(net_b, 'loopback', channel)
        net_b.subscribe(0x181, lambda cob, data, ts: seen.append((cob, bytes(data))))

        def boom(cob, data, ts):
            raise RuntimeError('callback failed')

        net_b.subscribe(0x182, boom)
        with caplog.at_level(logging.ERROR, logger='canopen.network'):
            net_a.send_message(0x182, b'\x00')    # does not raise here
            net_a.send_message(0x181, b'\x05\x06')
        assert seen == [(0x181, b'\x05\x06')]
        assert 'callback failed' in caplog.text
    finally:
        net_a.disconnect()
        net_b.disconnect()


def test_virtual_drives_refuse_an_unknown_bus():
    from ulel_sim.hardware.virtual_drive import VirtualDrives
    from ulel_sim.integrate import Plant
    from ulel_sim.model import ModelParams
    with pytest.raises(ValueError, match="virtual_drives.interface: must be one of"):
        VirtualDrives(Plant(ModelParams(), dt=0.004), 'x', interface='pcan')


def test_canopen_frames_skip_the_message_but_plain_listeners_still_get_one(channel):
    """canopen's send_message on a loopback network hands the frame to the peer network's
    subscribers without a python-can Message (their own copy of the data); a plain listener
    on that bus still gets a Message with canopen's fields, and a remote frame only it."""
    net_a, net_b = canopen.Network(), canopen.Network()
    seen, plain = [], []
    try:
        connect_network(net_a, 'loopback', channel)
        connect_network(net_b, 'loopback', channel)
        net_b.bus.attach(plain.append)
        net_b.subscribe(0x201, lambda cob, data, ts: seen.append(data))
        buf = bytearray(b'\x01\x02')
        net_a.send_message(0x201, buf)
        buf[0] = 9                         # the sender reuses its buffer: the copy stands
        net_a.send_message(0x201, buf, remote=True)
        assert seen == [bytearray(b'\x01\x02')]      # a remote frame (no data) is no PDO
        assert [(m.arbitration_id, bytes(m.data), m.is_remote_frame, m.is_extended_id,
                 m.is_rx) for m in plain] == [(0x201, b'\x01\x02', False, False, True),
                                             (0x201, b'', True, False, True)]
        assert seen[0] is not plain[0].data
        net_a.send_message(0x12345, b'')                # an extended id
        assert plain[-1].is_extended_id
    finally:
        net_a.disconnect()
        net_b.disconnect()
    with pytest.raises(RuntimeError, match='Not connected'):
        net_a.send_message(0x201, b'\x00')           # as canopen's own, once disconnected


def test_a_frame_between_two_canopen_networks_builds_no_message(channel, monkeypatch):
    net_a, net_b = canopen.Network(), canopen.Network()
    seen, built = [], []
    try:
        connect_network(net_a, 'loopback', channel)
        connect_network(net_b, 'loopback', channel)
        net_b.subscribe(0x80, lambda cob, data, ts: seen.append(cob))
        real = can.Message

        def counting(*a, **kw):
            built.append(1)
            return real(*a, **kw)
        monkeypatch.setattr(can, 'Message', counting)
        net_a.sync.transmit()
        assert seen == [0x80] and built == []
    finally:
        monkeypatch.undo()
        net_a.disconnect()
        net_b.disconnect()
