"""Virtual drives and a bridge on one in-process CAN channel: the set-up of the bridge's
tests and of ``bench/bench_bridge.py`` (``hardware_bridge --virtual-drives`` builds its own,
with its node's life cycle), and the one way down of a bridge and its drives (:func:`release`,
:func:`on_bus`, :class:`RigPair`: ``ulel-rig``, ``hardware_bridge``, the tests)."""
from __future__ import annotations

import contextlib
import sys
import time
from typing import Callable

from .bridge import Bridge, BridgeConfig
from .units import DEFAULT_JOINTS
from .virtual_drive import VirtualDrives, unique_channel


def release(bridge, drives=None) -> None:
    """The bridge stops (drives disabled: zero torque, disable voltage, NMT pre-operational),
    then it and the drives leave the bus; each step also when the one before raised. The one
    way down of a bridge and its drives (tests, benches, ``ulel-rig``, ``hardware_bridge``)."""
    try:
        if bridge is not None:
            bridge.stop()
    finally:
        try:
            if bridge is not None:
                bridge.close()
        finally:
            if drives is not None:
                drives.close()


@contextlib.contextmanager
def on_bus(bridge, drives=None, *, open_bridge: bool = True):
    """``(bridge, drives)`` on their bus: the drives (if any) join first, then the bridge
    (``open_bridge`` false: :func:`~ulel_sim.hardware.bringup.configure` opens it); on the
    way out :func:`release`, also on an error."""
    try:
        if drives is not None:
            drives.open()
        if open_bridge:
            bridge.open()
        yield bridge, drives
    finally:
        release(bridge, drives)


class RigPair:
    """A bridge ``br`` and its drives ``vd`` (None: real drives) as a context manager
    (:func:`on_bus`, the bridge left to ``configure``); :meth:`joined` runs once both are
    on the bus."""

    br = None
    vd = None

    def __enter__(self):
        self._bus = on_bus(self.br, self.vd, open_bridge=False)
        self._bus.__enter__()
        try:
            self.joined()
        except BaseException:
            self._bus.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, *exc):
        return self._bus.__exit__(*exc)

    def joined(self) -> None:
        """After the drives joined the bus (fault hooks of a test rig)."""


@contextlib.contextmanager
def virtual_rig(plant, *, bus: str = 'loopback', sample: str = 'at_sync',
                heartbeat_clock: str = 'sync', drive_joints=DEFAULT_JOINTS,
                drives_kw: dict | None = None, clock: Callable[[], float] = time.monotonic,
                start: bool = True, prefix: str = 'ulel-rig', **cfg):
    """``(bridge, drives)`` on a fresh channel of ``bus`` (``loopback`` or ``virtual``).

    The drives move ``plant`` (``sample``, ``heartbeat_clock``, ``drive_joints`` and
    ``drives_kw`` as :class:`~ulel_sim.hardware.virtual_drive.VirtualDrives` takes them);
    ``cfg`` are :class:`~ulel_sim.hardware.bridge.BridgeConfig` fields, ``clock`` the
    bridge's. Both join the bus; ``start`` also brings the drives up. On the way out the
    bridge stops (drives disabled) and both leave the bus, also on an error.
    """
    channel = unique_channel(prefix)
    vd = VirtualDrives(plant, channel, drive_joints, sample=sample,
                       heartbeat_clock=heartbeat_clock, interface=bus, **(drives_kw or {}))
    br = Bridge(BridgeConfig(interface=bus, channel=channel, **cfg), clock=clock)
    with on_bus(br, vd):
        if start:
            br.start()
        yield br, vd
