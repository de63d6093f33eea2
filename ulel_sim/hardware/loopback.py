"""An in-process CAN bus without bus threads, for the virtual drives.

python-can's ``virtual`` interface hands every frame to a queue per receiver (a deep copy
each) and each side's ``can.Notifier`` thread takes it from there: per 250 Hz cycle of the
bridge that is one thread hand-off for the RPDOs + SYNC and one more for the TPDOs, both
under the GIL, next to the node's own executor (profiled in a virtual-bridge session: the
two notifier threads took about a fifth of a core, and the SYNC -> TPDO wait 0.86 ms).

:class:`LoopbackBus` (interface name ``loopback``) delivers instead in the sender's thread:
:meth:`LoopbackBus.send` gives each other bus of the channel a fresh copy of the frame and
runs that bus's listeners (the ``canopen.Network`` that :func:`connect_network` attached)
before it returns. A SYNC sent by the bridge's tick thread thus runs the drives' SYNC
handler (the plant step and their TPDOs, which run the bridge's TPDO callbacks) within the
call, and the bridge's wait for the TPDOs finds them in. Deliveries to one bus are
serialized by a lock of that bus, as a notifier thread would serialize them; a listener's
exception is logged by canopen's ``MessageListener`` and never reaches the sender. A
canopen network on the bus sends without python-can Messages (:meth:`LoopbackBus.send_frame`,
installed by :func:`connect_network` as its ``send_message``: canopen built one per frame
and the bus one more per receiver, a tenth of a virtual cycle); a plain listener still gets
a Message.

Lock order (no deadlock): a frame's handlers may send further frames (the drives answer
SYNC and SDO requests), never the bridge's handlers, so deliveries nest only as
``drives -> bridge``. What the bus does not model (the virtual interface does not either):
bit timing, arbitration, bus load, error frames.

The real bus (``socketcan``) and python-can's ``virtual`` keep their notifier threads;
``hardware_bridge`` runs its virtual drives on ``virtual.bus`` (``loopback`` by default).
"""
from __future__ import annotations

import logging
import threading
import time

import can
import canopen
from canopen.network import MessageListener

INTERFACE = 'loopback'
#: python-can interfaces the virtual drives can use
BUSES = (INTERFACE, 'virtual')

_canopen_log = logging.getLogger('canopen.network')
_channels: dict[object, list['LoopbackBus']] = {}
_channels_lock = threading.Lock()


def _to_listeners(listeners, msg: can.Message) -> None:
    """``msg`` to each python-can ``Listener`` or plain callable, in order."""
    for listener in listeners:
        if hasattr(listener, 'on_message_received'):
            listener.on_message_received(msg)
        else:
            listener(msg)


class LoopbackBus(can.BusABC):
    """A python-can bus whose :meth:`send` runs the other buses' listeners in place.

    Parameters
    ----------
    channel : hashable
        Buses with the same channel (in this process) see each other's frames.
    receive_own_messages : bool
        Also deliver a frame to the sender's own listeners.
    """

    def __init__(self, channel, receive_own_messages: bool = False, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f'Loopback bus channel {channel}'
        self.receive_own_messages = receive_own_messages
        self._listeners: list = []
        #: canopen Networks among the listeners (their MessageListener): a frame sent by
        #: :meth:`send_frame` goes to them without a python-can Message
        self._networks: list = []
        self._others: list = []
        self._deliver_lock = threading.RLock()
        self._closed = threading.Event()
        with _channels_lock:
            _channels.setdefault(channel, []).append(self)

    def attach(self, listener) -> None:
        """Run ``listener(msg)`` (a python-can ``Listener`` or callable) for every frame
        another bus of the channel sends."""
        self._listeners.append(listener)
        if isinstance(listener, MessageListener):
            self._networks.append(listener.network)
        else:
            self._others.append(listener)

    def _peers(self) -> list:
        if self._closed.is_set():
            raise can.CanOperationError('Cannot operate on a closed bus')
        with _channels_lock:
            return [b for b in _channels.get(self.channel_id, ())
                    if b is not self or self.receive_own_messages]

    def send_frame(self, can_id: int, data, remote: bool = False) -> None:
        """``canopen.Network.send_message``'s frame (standard or extended id by its value,
        as canopen builds it) to every other bus of the channel, as :meth:`send` delivers a
        Message: the canopen networks among their listeners are given it without one (what
        canopen's ``MessageListener`` does with a Message: ``notify``, a callback's error
        logged by canopen, a remote frame ignored), any other listener a Message."""
        now = time.time()
        for bus in self._peers():
            bus._deliver_frame(can_id, data, remote, now, bus is not self)

    def _deliver_frame(self, can_id, data, remote, now, is_rx) -> None:
        if self._closed.is_set():
            return
        with self._deliver_lock:
            if not remote:
                for net in self._networks:
                    try:
                        net.notify(can_id, bytearray(data), now)   # a copy per receiver
                    except Exception as exc:         # as canopen's MessageListener
                        _canopen_log.error(str(exc))
            if self._others:
                _to_listeners(self._others, can.Message(
                    timestamp=now, arbitration_id=can_id, is_extended_id=can_id > 0x7FF,
                    is_remote_frame=remote, channel=self.channel_id, data=bytearray(data),
                    is_rx=is_rx, check=False))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now = time.time()
        for bus in self._peers():
            # a copy per receiver: canopen keeps a received PDO's data (a bytearray) as its
            # own, and the sender reuses its PDO buffer for the next frame
            bus._deliver(can.Message(
                timestamp=now, arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=bus is not self,
                check=False))

    def _deliver(self, msg: can.Message) -> None:
        if self._closed.is_set():
            return
        with self._deliver_lock:
            _to_listeners(self._listeners, msg)

    def _recv_internal(self, timeout):
        # frames never queue here; a notifier thread on this bus just idles until shutdown
        self._closed.wait(timeout)
        return None, False

    def shutdown(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
            with _channels_lock:
                buses = _channels.get(self.channel_id, [])
                if self in buses:
                    buses.remove(self)
                if not buses:
                    _channels.pop(self.channel_id, None)
        super().shutdown()


def channel_open(channel) -> bool:
    """True while a loopback bus of ``channel`` is open in this process."""
    with _channels_lock:
        return channel in _channels


def connect_network(net, interface: str, channel, **kwargs):
    """``net.connect(interface=..., channel=..., **kwargs)``, or on ``loopback`` a
    :class:`LoopbackBus` whose frames run ``net``'s listeners in the sender's thread."""
    if interface != INTERFACE:
        return net.connect(interface=interface, channel=channel, **kwargs)
    bus = LoopbackBus(channel, receive_own_messages=kwargs.get('receive_own_messages', False))
    net.bus = bus
    try:
        net.connect()
        for listener in net.listeners:
            bus.attach(listener)
        net.send_message = _frame_sender(net, bus)
    except BaseException:
        bus.shutdown()
        raise
    return net


def _frame_sender(net, bus):
    """``net.send_message`` on a loopback bus: the frame without a python-can Message
    (canopen builds one per frame, and the bus one more per receiver), under the network's
    send lock as canopen's own; on any other bus (after a disconnect) canopen's own."""
    def send_message(can_id: int, data, remote: bool = False) -> None:
        if net.bus is not bus:
            return canopen.Network.send_message(net, can_id, data, remote)
        with net.send_lock:
            bus.send_frame(can_id, data, remote)
        net.check()
    return send_message


def disconnect_network(net, who: str, log) -> None:
    """Leave the bus of ``net`` (a canopen Network; nothing if it has none). Best effort on
    the way out: a failure is logged as a warning of ``who``, never raised."""
    try:
        if net.bus is not None:
            net.disconnect()
    except Exception as exc:   # pragma: no cover - best effort on the way out
        log.warning('%s: disconnect failed: %s', who, exc)
