"""The README is true for every command: each ```bash block of README.md, parsed at test time,
runs line by line, in order, and every command exits 0.

How the commands run (the only changes made to them, uniform and stated here):

- cwd is one temporary folder for the whole README, holding a symlink to every top-level entry
  of the repository except ``out`` (so ``scripts/...``, ``config/...`` and ``.venv`` resolve and
  every ``out/...`` the commands write lands in the temporary folder); the venv's ``bin`` is
  first on ``PATH``; the blocks run in README order, so later commands read what earlier ones
  wrote (``ulel-report out/s1 out/rt out/bridge`` after the sessions that make them);
- duration: ``--duration`` is forced to ``DURATION_S`` (replaced, or appended when absent) for
  ``scripts/session.sh``, ``scripts/demo.sh`` and ``ulel-batch``; a seed range (``--seed A-B``)
  becomes ``--seed 0-1``;
- the Dask block runs on 127.0.0.1: ``tcp://HEAD:8786`` -> ``tcp://127.0.0.1:<free port>``
  (and the scheduler's ``--port``),
  ``--host 127.0.0.1 --no-dashboard`` added to the scheduler and workers (nothing listens
  beyond localhost, no fixed dashboard port); the scheduler and workers are background
  processes (the test waits until the workers have joined, as a user would), stopped by PID
  after the block (SIGTERM, then SIGKILL).

Beyond the exit code: every ``--out`` / ``--bag`` path a command was given exists after it, and
``scripts/demo.sh`` leaves the report the README names (``out/demo/report/index.html``).

Exit codes: every command must exit 0, except the README's documented exit 3 of a real-time
session (``--realtime``, ``--bridge virtual``) whose only faults are timing ones (deadline
misses over ``--max-miss-rate``; the bridge's safe state on a late SYNC cycle): on a loaded
2-core machine that verdict is the load's, so it is accepted when ``outcome.json`` names only
such reasons and the run is otherwise good (every node exited 0, recording complete); see
``_timing_verdict``.

Commands not run, each with its reason, are in ``NOT_RUN``; a command listed there must still
be in the README (a stale entry fails), and any other command that cannot run fails the test.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / 'README.md'
BIN = Path(sys.executable).parent          # the venv's bin (scripts/test.sh runs its python)

DURATION_S = '2'                           # simulated seconds of every session / batch run
SEEDS = '0-1'                              # seed range of every sweep
DURATION_CMDS = ('scripts/session.sh', 'scripts/demo.sh', 'ulel-batch')
COMMAND_TIMEOUT_S = 600                    # a hang guard only, never an assertion on time

# command (first words, as written) -> why it is not run here
NOT_RUN = {
    'scripts/test.sh': 'the whole test suite, of which this test is part (it would run itself)',
    'ulel-identify': 'needs the 60 s excitation session this test shortens to 2 s (refused as too '
                     'short); test_identify runs it on 60 s sessions',
    'ulel-batch --config out/ident/arm.yaml': 'needs the file ulel-identify writes (not run here, '
                                              'above); test_identify runs sessions on it',
}

# long-running servers of a block: started in the background, stopped by PID after the block
SERVERS = ('dask scheduler', 'dask worker')


def readme_blocks(text: str):
    """The ```bash blocks of ``text``: a list of (line number, [command, ...]).

    A command is one logical line (backslash continuations joined), comments removed.
    """
    blocks = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].strip() == '```bash':
            start = i + 1
            cmds, cur = [], ''
            i += 1
            while lines[i].strip() != '```':
                line = lines[i]
                if line.rstrip().endswith('\\'):
                    cur += line.rstrip()[:-1] + ' '
                else:
                    cur += line
                    if shlex.split(cur, comments=True):
                        cmds.append(cur)
                    cur = ''
                i += 1
            blocks.append((start + 1, cmds))
        i += 1
    return blocks


def _words(cmd: str):
    return shlex.split(cmd, comments=True)


def _excluded(words) -> str | None:
    for key, why in NOT_RUN.items():
        if words[:len(key.split())] == key.split():
            return why
    return None


def _is_server(words) -> bool:
    return any(words[:2] == s.split() for s in SERVERS)


def rewrite(words, port: int):
    """The command as run: the stated duration/seed/Dask rewrites, nothing else."""
    w = list(words)
    if w[0] in DURATION_CMDS:
        if '--duration' in w:
            w[w.index('--duration') + 1] = DURATION_S
        else:
            w += ['--duration', DURATION_S]
        if '--seed' in w:
            j = w.index('--seed') + 1
            if re.fullmatch(r'\d+-\d+', w[j]):
                w[j] = SEEDS
    for j, a in enumerate(w):                # a cluster address, the scheduler's port
        if a.startswith('tcp://'):
            w[j] = f'tcp://127.0.0.1:{port}'
        elif j and w[j - 1] == '--port' and w[0] == 'dask':
            w[j] = str(port)
    if _is_server(w):
        w += ['--host', '127.0.0.1', '--no-dashboard']
    return w


BLOCKS = readme_blocks(README.read_text())


@pytest.fixture(scope='module')
def workdir(tmp_path_factory):
    """The README's cwd: symlinks to the repository's top level, minus ``out``."""
    d = tmp_path_factory.mktemp('readme')
    for entry in ROOT.iterdir():
        if entry.name != 'out':
            (d / entry.name).symlink_to(entry)
    return d


def _env(workdir: Path):
    env = dict(os.environ)
    env['PATH'] = f'{BIN}{os.pathsep}{env.get("PATH", "")}'
    env['DASK_TEMPORARY_DIRECTORY'] = str(workdir / 'dask-tmp')
    return env


def _stop(procs):
    """SIGTERM each background process group we started (by PID), SIGKILL after 10 s."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + 10.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def _run(words, cwd, env, log):
    """Run one command to its end in its own process group; (exit code, output)."""
    p = subprocess.Popen(words, cwd=cwd, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                         start_new_session=True, text=True)
    try:
        out, _ = p.communicate(timeout=COMMAND_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, _ = p.communicate()
        out += f'\n[test_readme: killed after {COMMAND_TIMEOUT_S} s]'
    log.write(f'$ {shlex.join(words)}\n{out}\n[exit {p.returncode}]\n')
    return p.returncode, out


# the one-line reasons of a real-time verdict that are the machine's timing, not the code's:
# deadline misses over the threshold, the bridge's latch on a late SYNC cycle, and the plant
# side's command watchdog after a stall of the machine kept the controller's commands late
# (seen in CI: a 333 ms stall in a 2 s virtual-bridge session)
TIMING_REASONS = (r'.*: deadline misses \d+ of \d+ samples \(.*\) exceed --max-miss-rate .*',
                  r'.* was in its safe state for \d+ samples .* without an e-stop: '
                  r'bridge: SYNC deadline missed: .*',
                  r'.* was in its safe state for \d+ samples .* without an e-stop: '
                  r'no /torque_command for \d+ samples')


def _timing_verdict(words, workdir: Path) -> bool:
    """True if ``words`` is a real-time ``session.sh`` run whose only faults, by its
    ``outcome.json``, are timing ones (``TIMING_REASONS``: the documented exit 3 for deadline
    misses over ``--max-miss-rate``, the bridge's safe state on a late SYNC, or the command
    watchdog's safe state on late commands), which on a
    loaded 2-core machine are the load's, not the code's (tests never assert wall-clock
    times); the run must still have ended with every node good and the recording complete."""
    if words[0] != 'scripts/session.sh' or not ({'--realtime', '--bridge'} & set(words)):
        return False
    out = workdir / words[words.index('--out') + 1]
    o = json.loads((out / 'outcome.json').read_text())
    reasons = o['reason'].removeprefix('not a good run: ').split('; ')
    return (o['exit_code'] == 3 and not o['failed'] and o['quality']['complete'] is True
            and all(rc == 0 for rc in o['exit_codes'].values())
            and all(any(re.fullmatch(t, r) for t in TIMING_REASONS) for r in reasons))


def _wait_for_cluster(addr: str, procs, n_workers: int):
    """Block until the scheduler at ``addr`` has ``n_workers`` workers (event-driven)."""
    from distributed import Client
    deadline = time.monotonic() + 180
    while True:
        assert all(p.poll() is None for p in procs), 'a Dask process exited at start-up'
        try:
            with Client(addr, timeout='5s') as c:
                c.wait_for_workers(n_workers, timeout=180)
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def test_readme_has_runnable_blocks():
    """The parser finds the README's command blocks, and every NOT_RUN entry is still there."""
    cmds = [_words(c) for _, block in BLOCKS for c in block]
    assert len(BLOCKS) >= 4 and len(cmds) >= 10, BLOCKS
    for key in NOT_RUN:
        assert any(w[:len(key.split())] == key.split() for w in cmds), \
            f'NOT_RUN entry {key!r} is no longer a README command: remove it'


def test_rewrite_is_the_stated_one():
    """Only --duration (replaced or appended), a seed range and the Dask address change."""
    r = rewrite(_words('scripts/session.sh --duration 100 --seed 0 --out out/s1'), 4242)
    assert r == ['scripts/session.sh', '--duration', DURATION_S, '--seed', '0', '--out', 'out/s1']
    assert rewrite(['scripts/demo.sh'], 1) == ['scripts/demo.sh', '--duration', DURATION_S]
    r = rewrite(_words("ulel-batch --sweep --seed 0-19 --scheduler tcp://HEAD:8786"), 4242)
    assert r == ['ulel-batch', '--sweep', '--seed', SEEDS, '--scheduler',
                 'tcp://127.0.0.1:4242', '--duration', DURATION_S]
    assert rewrite(['dask', 'scheduler', '--port', '8786'], 4242) == [
        'dask', 'scheduler', '--port', '4242', '--host', '127.0.0.1', '--no-dashboard']
    assert rewrite(_words('ulel-bag info out/s1'), 4242) == ['ulel-bag', 'info', 'out/s1']


@pytest.mark.parametrize('line,block', BLOCKS, ids=[f'README.md:{n}' for n, _ in BLOCKS])
def test_readme_block(line, block, workdir):
    """Every command of the block (in order) exits 0; servers run for the block's duration."""
    env = _env(workdir)
    port = free_port()
    servers, logs = [], []
    ran = 0
    try:
        with open(workdir / f'block_{line}.log', 'w') as log:
            for cmd in block:
                words = _words(cmd)
                if _excluded(words):
                    continue
                w = rewrite(words, port)
                if _is_server(words):
                    slog = open(workdir / f'block_{line}_{len(servers)}.log', 'w')
                    logs.append(slog)
                    servers.append(subprocess.Popen(
                        w, cwd=workdir, env=env, stdout=slog, stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL, start_new_session=True))
                    if words[:2] == ['dask', 'worker']:
                        n = int(w[w.index('--nworkers') + 1]) if '--nworkers' in w else 1
                        _wait_for_cluster(f'tcp://127.0.0.1:{port}', servers, n)
                    ran += 1
                    continue
                rc, out = _run(w, workdir, env, log)
                ran += 1
                if rc == 3 and _timing_verdict(words, workdir):
                    log.write('[exit 3 accepted: a timing verdict, see _timing_verdict]\n')
                    rc = 0                 # documented: real-time deadline misses (see top)
                assert rc == 0, (f'README.md block at line {line}: `{cmd.strip()}` '
                                 f'(run as `{shlex.join(w)}`) exited {rc}:\n{out[-3000:]}')
                for flag in ('--out', '--bag'):     # every tool writes where it is told
                    if flag in w:
                        assert (workdir / w[w.index(flag) + 1]).exists(), \
                            f'`{shlex.join(w)}` exited 0 but wrote no {flag} {w[w.index(flag) + 1]}'
                if w[0] == 'scripts/demo.sh':        # the README: its report is there
                    assert (workdir / 'out/demo/report/index.html').is_file(), out[-3000:]
    finally:
        _stop(servers[::-1])
        for f in logs:
            f.close()
    assert ran > 0, f'README.md block at line {line}: no command ran'


# ------------------------------------------------------------------ figures the README states

#: "`name` (value" and "`name`, value," / "= ..." : a setting named with its default
STATED_DEFAULT = (re.compile(r'`([a-z][a-z0-9_.]*)`\s+\((\d+(?:\.\d+)?)(?:\)| =)'),
                  re.compile(r'`([a-z][a-z0-9_.]*)`,\s*(\d+(?:\.\d+)?)(?: =|,|\))'))


def stated_defaults(text: str) -> list[tuple[str, str, list]]:
    """``(name, value stated, the schema's defaults of that name)`` of every setting of
    ``config.SCHEMA`` or ``config.NODE_OPTIONS`` (any node) that ``text`` names with a number
    beside it, e.g. "`watchdog_hold_periods` (3)" or "`bridge.gap_periods`, 1.5,"."""
    from ulel_session import config as C
    out = []
    for pat in STATED_DEFAULT:
        for m in pat.finditer(text):
            name, d = m.group(1), []
            sec, _, key = name.partition('.')
            if key and key in C.SCHEMA.get(sec, {}):
                d.append(C.SCHEMA[sec][key].default)
            d += [opts[name].default for opts in C.NODE_OPTIONS.values() if name in opts]
            if d:
                out.append((name, m.group(2), d))
    return out


def wrong_defaults(text: str) -> list[str]:
    return [f'{n}: README says {v}, the schema {d}' for n, v, d in stated_defaults(text)
            if not any(isinstance(x, (int, float)) and not isinstance(x, bool)
                       and float(x) == float(v) for x in d)]


def test_the_defaults_the_readme_states_are_the_schema_s():
    """Every default the README gives beside a setting's name is the one config.py holds
    (watchdog, grace, the bridge's gap/loss/burst periods, real-time priorities, ports)."""
    text = (ROOT / 'README.md').read_text()
    assert len(stated_defaults(text)) >= 10
    assert wrong_defaults(text) == []


def test_the_readme_default_check_can_fail():
    text = 'a late command is held `watchdog_hold_periods` (4) samples; `bridge.gap_periods`, 1.5,'
    assert wrong_defaults(text) == ['watchdog_hold_periods: README says 4, the schema [3, 3]']


def test_the_readme_states_the_module_size_the_lint_holds():
    """The Design section's module size is the one test_one_way checks."""
    text = (ROOT / 'README.md').read_text()
    assert 'No module over 800 lines' in text
    assert 'def test_no_module_over_800_lines' in (ROOT / 'test' / 'test_one_way.py').read_text()
