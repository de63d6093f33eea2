"""ulel-batch --sweep --scheduler: the same runs on a Dask distributed cluster (a scheduler
and two workers started here on 127.0.0.1) give the local pool's results bit for bit."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

from ulel_session import batch

ROOT = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).with_name('dask')


def _stop(procs):
    """SIGTERM each process we started (by PID), SIGKILL what is still there after 10 s."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


@pytest.fixture
def cluster(tmp_path):
    """``tcp://127.0.0.1:PORT`` of a scheduler with two one-thread workers (own ports)."""
    port = free_port()
    addr = f'tcp://127.0.0.1:{port}'
    env = dict(os.environ, PYTHONPATH=str(ROOT), DASK_TEMPORARY_DIRECTORY=str(tmp_path))
    procs = []
    logs = []
    try:
        def start(name, argv):
            log = open(tmp_path / f'{name}.log', 'w')
            logs.append(log)
            procs.append(subprocess.Popen([str(DASK)] + argv, cwd=tmp_path, env=env,
                                          stdout=log, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL))
        start('scheduler', ['scheduler', '--host', '127.0.0.1', '--port', str(port),
                            '--no-dashboard', '--no-show'])
        for i in range(2):
            start(f'worker{i}', ['worker', addr, '--host', '127.0.0.1', '--nthreads', '1',
                                 '--no-nanny', '--no-dashboard', '--name', f'w{i}',
                                 '--local-directory', str(tmp_path / f'w{i}')])
        from distributed import Client
        deadline = time.monotonic() + 120
        while True:                      # the scheduler binds its port after start-up
            assert all(p.poll() is None for p in procs), \
                ''.join((tmp_path / f).read_text() for f in ('scheduler.log',))
            try:
                with Client(addr, timeout='5s') as c:
                    c.wait_for_workers(2, timeout=120)
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        yield addr
    finally:
        _stop(procs[::-1])
        for log in logs:
            log.close()


def _strip(runs):
    return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in runs]


def test_cluster_sweep_equals_local_pool_bit_for_bit(cluster, tmp_path, capsys):
    argv = ['--sweep', '--controller', 'classic,adaptive,shtessel', '--seed', '0,1',
            '--initial-gains', 'good;bad', '--duration', '0.6', '--quiet']
    assert batch.main(argv + ['--jobs', '2', '--out', str(tmp_path / 'local.json')]) == 0
    assert batch.main(argv + ['--scheduler', cluster,
                              '--out', str(tmp_path / 'cluster.json')]) == 0
    capsys.readouterr()
    local = json.loads((tmp_path / 'local.json').read_text())
    remote = json.loads((tmp_path / 'cluster.json').read_text())
    assert len(local['runs']) == 2 + 4 + 4
    # same runs in the same order, every figure identical (JSON text: bit for bit)
    assert json.dumps(_strip(local['runs'])) == json.dumps(_strip(remote['runs']))
    assert local['groups'] == remote['groups']
    assert remote['settings']['scheduler'] == cluster
    # the runs were executed by the cluster's workers, and both took part
    from distributed import Client
    with Client(cluster, timeout='10s') as c:
        counts = c.run(lambda dask_worker: dask_worker.state.executed_count)
    assert len(counts) == 2 and all(n >= 1 for n in counts.values()), counts
    assert sum(counts.values()) == len(remote['runs']), counts
