"""The virtual drives' side of the cyclic PDOs: codecs of the mapping the master wrote.

A drive (python-canopen ``LocalNode``) rebuilds its codecs when the master rewrites a
mapping (:func:`codecs`). At each SYNC the RPDOs received since the last one are cut into
their mapped objects by byte offsets (:func:`apply_rpdos`), and the TPDOs are packed with one
``struct`` each (``od.pdo_struct``, the bridge's own codec): the same bytes as python-canopen's
per-variable ``PdoVariable`` path, which cost most of a virtual cycle (its ``raw`` getter
formats a debug text on every read). Anything the codec does not handle (a mapping that is
not whole bytes, a frame of another length) takes python-canopen's own path.
"""
from __future__ import annotations

from . import od as OD

#: mapped objects whose write has no effect beyond the store (no write callback of the
#: virtual drive acts on them, ``test_bridge_virtual``): an RPDO puts their bytes straight
#: into the dictionary; every other mapped object (the controlword) goes through ``set_data``
PLAIN_RPDO_OBJECTS = frozenset({OD.TARGET_TORQUE, OD.CURRENT_SETPOINT})


def codecs(node) -> tuple[list, list]:
    """``(rpdo_codec, tpdo_codec)`` of ``node``'s enabled PDOs (after ``rpdo.read()`` and
    ``tpdo.read()``).

    Returns
    -------
    rpdo_codec : list of (n, PdoMap, frame bytes or None, [(index, subindex, bytes)])
        None: a mapping with an entry that is not whole bytes.
    tpdo_codec : list of (PdoMap, struct.Struct or None, [(index, subindex, ODVariable)])
        None: a mapping ``od.pdo_struct`` cannot pack (python-canopen encodes it).
    """
    rx = []
    for n, m in node.rpdo.map.items():
        if not m.enabled or not m.map:
            continue
        mapped = [(v.index, v.subindex, v.length) for v in m.map if v.length]
        whole = all(bits % 8 == 0 for _, _, bits in mapped)
        rx.append((n, m, sum(b for *_, b in mapped) // 8 if whole else None,
                   [(i, s, b // 8) for i, s, b in mapped]))
    tx = []
    for m in node.tpdo.map.values():
        if not m.enabled or not m.map:
            continue
        mapped = [v for v in m.map if v.length]
        try:                     # whole-byte integers (every mapping the bridge writes)
            st = OD.pdo_struct([(v.index, v.subindex, v.length) for v in mapped],
                               node.object_dictionary)
        except ValueError:       # anything else: python-canopen's own encoding
            st = None
        tx.append((m, st, [(v.index, v.subindex, v.od) for v in mapped]))
    return rx, tx


def apply_rpdos(node, rpdo_codec, last_ts: dict) -> bool:
    """Write the RPDOs received since the last SYNC (``PdoMap.timestamp`` newer than
    ``last_ts[n]``, which is updated) into ``node``'s dictionary; returns whether any was.

    Each object goes in as python-canopen's ``PdoVariable`` would write it: through
    ``set_data`` (its write callbacks) or, for :data:`PLAIN_RPDO_OBJECTS`, straight into
    the store. A frame of another length than its mapping takes python-canopen's own path
    (which refuses a short frame).
    """
    fresh = False
    for n, m, size, objs in rpdo_codec:
        if m.timestamp is None or m.timestamp == last_ts.get(n):
            continue
        last_ts[n] = m.timestamp
        fresh = True
        data = m.data
        if size is None or len(data) != size:
            for var in m.map:
                if var.length:
                    node.set_data(var.index, var.subindex, var.get_data())
            continue
        off = 0
        for index, sub, nbytes in objs:
            chunk = bytes(data[off:off + nbytes])
            off += nbytes
            if index in PLAIN_RPDO_OBJECTS:
                node.data_store.setdefault(index, {})[sub] = chunk
            else:
                node.set_data(index, sub, chunk)
    return fresh


def stored(node, var) -> int:
    """Sub-index 0 of ``var`` (an ODVariable of ``node``'s dictionary) as an SDO upload
    reads it when no read callback serves it: the store, else the dictionary's value or
    default (``LocalNode.get_data``)."""
    try:
        data = node.data_store[var.index][0]
    except KeyError:
        data = node.get_data(var.index, 0)
    return var.decode_raw(data)
