"""Benchmark of ulel_session.bag: write and read-back rates, peak memory.

Writes N small messages of the size of a ULEL ``Float64MultiArray`` (two labelled layout dims,
10 doubles: ~190 bytes of CDR) round-robin over 8 topics through ``BagWriter.write()``, then
reads them back with ``BagReader.messages()``. Prints messages/s, file size and the peak RSS
of the process (psutil), per compression.

Usage::

    python bench/bench_bag.py [N] [--compression zstd lz4 none]

The target is >= 20,000 messages/s through write() on a 2-core machine.
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ulel_session.bag import BagReader, BagWriter  # noqa: E402

TOPICS = ['/joint_states', '/reference', '/disturbance', '/torque_command',
          '/controller_state', '/gains', '/pso/status', '/diagnostics_rate']


def cdr_template() -> bytes:
    """Float64MultiArray CDR bytes (rclpy if importable, else the same layout by hand)."""
    try:
        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        from rclpy.serialization import serialize_message
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension
        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label='quantity: e,e_dot,S,z,u', size=5, stride=10),
                        MultiArrayDimension(label='joint: shoulder,elbow', size=2, stride=2)]
        m.data = [0.0] * 10
        return serialize_message(m)
    except ImportError:  # pragma: no cover
        out = bytearray(b'\x00\x01\x00\x00') + struct.pack('<I', 2)
        for label, size, stride in ((b'quantity: e,e_dot,S,z,u', 5, 10),
                                    (b'joint: shoulder,elbow', 2, 2)):
            while len(out) % 4:
                out.append(0)
            out += struct.pack('<I', len(label) + 1) + label + b'\x00'
            while (len(out) - 4) % 4:
                out.append(0)
            out += struct.pack('<II', size, stride)
        out += struct.pack('<II', 0, 10)
        while (len(out) - 4) % 8:
            out.append(0)
        return bytes(out + bytes(80))


class PeakRss:
    """Samples the process RSS every 10 ms (psutil) while running."""

    def __init__(self):
        import psutil
        self.proc = psutil.Process()
        self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, self.proc.memory_info().rss)

    def __enter__(self):
        self.start_rss = self.proc.memory_info().rss
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)


def run(n: int, compression: str, workdir: Path) -> dict:
    template = cdr_template()
    head = template[:-80]  # the 10 doubles are the last 80 bytes
    pack = struct.Struct('<10d').pack
    bagdir = workdir / f'bag_{compression}'
    t0 = 1_700_000_000_000_000_000
    with PeakRss() as rss:
        w = BagWriter(bagdir, compression=compression)
        ids = [w.add_topic(t, 'std_msgs/msg/Float64MultiArray') for t in TOPICS]
        start = time.perf_counter()
        for k in range(n):
            data = head + pack(k, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0)
            t = t0 + k * 500_000
            w.write(ids[k & 7], data, t, t)
        w.close()
        write_s = time.perf_counter() - start
    size = sum(p.stat().st_size for p in bagdir.glob('*.mcap'))
    start = time.perf_counter()
    count = 0
    nbytes = 0
    for m in BagReader(bagdir).messages():
        count += 1
        nbytes += len(m.data)
    read_s = time.perf_counter() - start
    assert count == n and nbytes == n * len(template), (count, nbytes)
    return {'compression': compression, 'n': n, 'msg_bytes': len(template),
            'write_rate': n / write_s, 'read_rate': n / read_s, 'size': size,
            'peak_rss': rss.peak, 'rss_growth': rss.peak - rss.start_rss}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('n', nargs='?', type=int, default=200_000)
    ap.add_argument('--compression', nargs='+', default=['zstd', 'lz4', 'none'])
    args = ap.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix='bench_bag_'))
    try:
        print(f'{args.n} messages over {len(TOPICS)} topics, Float64MultiArray-sized CDR')
        print(f'{"compression":>11} {"bytes/msg":>9} {"write msg/s":>12} {"read msg/s":>11} '
              f'{"file MiB":>9} {"peak RSS MiB":>13} {"RSS growth MiB":>15}')
        for comp in args.compression:
            r = run(args.n, comp, workdir)
            print(f'{comp:>11} {r["msg_bytes"]:>9} {r["write_rate"]:>12,.0f} '
                  f'{r["read_rate"]:>11,.0f} {r["size"] / 2**20:>9.2f} '
                  f'{r["peak_rss"] / 2**20:>13.1f} {r["rss_growth"] / 2**20:>15.1f}')
        maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f'process max RSS (getrusage): {maxrss:.1f} MiB; target write rate >= 20,000 msg/s')
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
