"""Virtual drives and a bridge on one in-process CAN channel: the set-up of the bridge's
tests and of ``bench/bench_bridge.py`` (``hardware_bridge --virtual-drives`` builds its own,
with its node's life cycle)."""
from __future__ import annotations

import contextlib
import time
from typing import Callable

from .bridge import Bridge, BridgeConfig
from .units import DEFAULT_JOINTS
from .virtual_drive import VirtualDrives, unique_channel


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
    try:
        vd.open()
        br.open()
        if start:
            br.start()
        yield br, vd
    finally:
        try:
            br.stop()
        finally:
            br.close()
            vd.close()
