"""The plant side's own record (ulel_sim/plant_record.py): layout, torn tails, bound,
write errors, the merge with a bag's trace, and a session whose recorder is killed."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ulel_sim import plant_record as R
from ulel_sim.supervisor import Mode
from ulel_session.trace import empty_trace

DT = 0.004


def _write(path, n, block=250, max_samples=10_000, close=True, background=False):
    rec = R.PlantRecord(path, DT, max_samples, block_records=block, info={'node': 't'},
                        background=background)
    rng = np.random.default_rng(0)
    rows = []
    for k in range(n):
        q, qd, u = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
        latest = None if k == 0 else (k - 1, rng.normal(size=2))
        mode = Mode.RUNNING if k % 7 else Mode.WATCHDOG_SAFE
        rec.add(k, q, qd, latest, u, mode)
        rows.append((k, q, qd, latest, u, mode))
    if close:
        rec.close()
    return rec, rows


def test_round_trip_every_field(tmp_path):
    p = tmp_path / R.FILE_NAME
    rec, rows = _write(p, 600)
    assert rec.written == 600 and rec.blocks == 3 and rec.dropped == 0
    got, head = R.read_plant_record(p)
    assert head['complete'] and not head['truncated'] and head['blocks'] == 3
    assert head['dt'] == DT and head['info'] == {'node': 't'} and head['modes'] == list(R.MODES)
    assert got.shape == (600, len(R.FIELDS))
    C = R.COL
    for k, q, qd, latest, u, mode in rows:
        r = got[k]
        assert r[C['k']] == k
        assert_allclose(r[[C['q_shoulder'], C['q_elbow']]], q, rtol=0, atol=0)
        assert_allclose(r[[C['qd_shoulder'], C['qd_elbow']]], qd, rtol=0, atol=0)
        assert_allclose(r[[C['u_shoulder'], C['u_elbow']]], u, rtol=0, atol=0)
        assert R.MODES[int(r[C['mode']])] == mode.value
        if latest is None:
            assert r[C['cmd_k']] == -1 and np.isnan(r[C['cmd_shoulder']])
        else:
            assert r[C['cmd_k']] == latest[0]
            assert_allclose(r[[C['cmd_shoulder'], C['cmd_elbow']]], latest[1], rtol=0, atol=0)
    assert np.all(np.diff(got[:, C['wall_s']]) >= 0)


def test_background_writer_writes_the_same_file(tmp_path):
    """The real-time plant side hands its blocks to a writer thread: the file is the one the
    inline writer makes, byte for byte past the header's wall times, once it is closed."""
    a, b = tmp_path / 'inline.bin', tmp_path / 'thread.bin'
    _write(a, 777)
    rec, _ = _write(b, 777, background=True)
    assert rec.written == 777 and rec.blocks == 4 and rec.dropped == 0
    ga, ha = R.read_plant_record(a)
    gb, hb = R.read_plant_record(b)
    assert hb['complete'] and not hb['truncated'] and hb['blocks'] == ha['blocks'] == 4
    cols = [i for i, f in enumerate(R.FIELDS) if f != 'wall_s']
    assert_allclose(gb[:, cols], ga[:, cols], rtol=0, atol=0)


def test_background_writer_never_blocks_the_caller(tmp_path, monkeypatch):
    """A write the kernel holds up (a busy disk) holds up the writer thread only: the
    caller's flushes return, the blocks queue (at most MAX_QUEUED; more are dropped and
    counted), and everything queued is written once the write comes back."""
    import threading
    import time
    gate = threading.Event()
    real = R.PlantRecord._write

    def slow(self, data):
        if data[:4] == b'BLK1':
            gate.wait(10.0)
        return real(self, data)

    monkeypatch.setattr(R.PlantRecord, '_write', slow)
    monkeypatch.setattr(R, 'MAX_QUEUED', 3)
    rec = R.PlantRecord(tmp_path / R.FILE_NAME, DT, 10_000, block_records=10,
                        background=True)
    t0 = time.monotonic()
    for k in range(60):                  # 6 blocks: 3 queued (one of them being written)
        rec.add(k, (0.0, 0.0), (0.0, 0.0), None, (1.0, 2.0), Mode.RUNNING)
    assert time.monotonic() - t0 < 5.0   # not the 10 s the gate would cost
    assert rec.written == 0
    assert rec.dropped == 30
    assert rec.diagnostic_values()['record_samples'] == 30
    gate.set()
    rec.close()
    got, head = R.read_plant_record(tmp_path / R.FILE_NAME)
    assert head['complete'] and got.shape[0] == 30 == rec.written
    assert_allclose(got[:, R.COL['k']], np.arange(30), rtol=0, atol=0)


def test_a_torn_or_corrupt_tail_costs_only_its_block(tmp_path):
    p = tmp_path / R.FILE_NAME
    _write(p, 600, close=False)           # killed: no end marker, last 100 records unflushed
    got, head = R.read_plant_record(p)
    assert len(got) == 500 and not head['complete'] and not head['truncated']
    data = p.read_bytes()
    block = 16 + 250 * R.RECORD_BYTES
    header = len(data) - 2 * block
    for cut in (header + block + 5, header + block + 16 + 7 * R.RECORD_BYTES + 3,
                len(data) - 1):
        q = tmp_path / f'cut{cut}'
        q.write_bytes(data[:cut])
        got, head = R.read_plant_record(q)
        assert len(got) == 250 and head['truncated'] and not head['complete'], cut
        assert_allclose(got[:, 0], np.arange(250), rtol=0, atol=0)
    bad = bytearray(data)
    bad[header + block + 16 + 40] ^= 0xFF    # a flipped byte in the second block's payload
    q = tmp_path / 'flipped'
    q.write_bytes(bytes(bad))
    got, head = R.read_plant_record(q)
    assert len(got) == 250 and head['truncated']


def test_bounded_and_a_write_error_never_raises(tmp_path):
    p = tmp_path / R.FILE_NAME
    rec, _ = _write(p, 500, block=64, max_samples=300)
    got, head = R.read_plant_record(p)
    assert len(got) == 300 and rec.dropped == 200 and head['complete']
    assert rec.diagnostic_values() == {'record_samples': 300, 'record_dropped': 200}
    if os.path.exists('/dev/full'):            # every write fails with ENOSPC
        full = R.PlantRecord('/dev/full', DT, 100)
        assert full.error and 'No space' in full.error
        full.add(0, np.zeros(2), np.zeros(2), None, np.zeros(2), Mode.RUNNING)
        full.close()
        assert 'record_error' in full.diagnostic_values()


def test_not_a_record_is_refused_with_a_reason(tmp_path):
    p = tmp_path / 'x.bin'
    p.write_bytes(b'hello world, not a record')
    try:
        R.read_plant_record(p)
    except ValueError as exc:
        assert 'not a plant record' in str(exc)
    else:
        raise AssertionError('read a file that is not a record')


def test_merge_fills_what_the_bag_lacks_and_extends_it(tmp_path):
    p = tmp_path / R.FILE_NAME
    _write(p, 400)
    rec, head = R.read_plant_record(p)
    tr = empty_trace(300, DT)
    for a in (tr.q, tr.qd, tr.u_applied, tr.e, tr.u):
        a[:] = 7.0
    tr.u_applied[100:200] = np.nan                 # samples the recorder lost
    tr.q[150] = np.nan
    tr2, acc = R.merge_into_trace(tr, rec, head)
    assert len(tr2.t) == 400 and tr2.t[-1] == 399 * DT
    C = R.COL
    u = rec[:, [C['u_shoulder'], C['u_elbow']]]
    assert_allclose(tr2.u_applied[100:200], u[100:200], rtol=0, atol=0)
    assert_allclose(tr2.u_applied[300:], u[300:], rtol=0, atol=0)
    assert np.all(tr2.u_applied[:100] == 7.0) and np.all(tr2.u_applied[200:300] == 7.0)
    assert_allclose(tr2.q[150], rec[150, [C['q_shoulder'], C['q_elbow']]], rtol=0, atol=0)
    assert np.all(np.isnan(tr2.e[300:])) and np.all(tr2.e[:300] == 7.0)
    assert acc['samples'] == 400 and acc['first_missing'] is None and acc['complete']
    assert acc['filled_from_record'] == {'u_applied': 200, 'q': 101, 'qd': 100}
    assert acc['sources']['u_applied'] == 'bag + plant record'
    assert acc['safe_samples'] == len([k for k in range(400) if k % 7 == 0])


# ------------------------------------------------------------------------ a session

@pytest.mark.realtime
def test_recorder_killed_the_plant_record_has_every_sample(tmp_path):
    """Real time: the recorder SIGKILLed 2/3 into the session; the bag stops there, the
    plant's record has every sample, and ulel-analyze says where the torque came from."""
    from ulel_session import launch as L
    from ulel_session.analyze_cli import analyze
    state = {}

    def poll(sess):
        step = int(float(sess.listener.values.get('plant_sim', {}).get('step', 0) or 0))
        if 'killed' not in state and step >= 1000:
            os.kill(sess.children.pids()[L.RECORDER], signal.SIGKILL)
            state['killed'] = step
    s = L.session(tmp_path / 's', ['--controller', 'classic', '--duration', '6',
                                   '--realtime'],
                  domain_id=int(os.environ['ROS_DOMAIN_ID']), poll=poll)
    res = s.run()
    assert 'killed' in state
    assert L.RECORDER in res.degraded, res.reason
    rec, head = R.read_plant_record(tmp_path / 's' / R.FILE_NAME)
    assert head['complete'] and len(rec) == 1500
    assert_allclose(rec[:, R.COL['k']], np.arange(1500), rtol=0, atol=0)
    summ = analyze(tmp_path / 's', allow_truncated=True)
    acc = summ['plant_record']
    assert acc['samples'] == 1500 and acc['first_missing'] is None
    assert acc['filled_from_record']['u_applied'] > 0
    assert 'plant record' in summ['sources']['torque_applied'], summ['sources']
