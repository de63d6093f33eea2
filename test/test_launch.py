"""The one launcher (ulel_session/launch.py): session outcome, clean stop, faults, flags.

Pure parts (the verdict of :mod:`ulel_session.outcome`) are tested alone; the rest with real
node processes in short sessions, each in a ROS domain of its own (localhost discovery).
Reactions are counted in samples; no wall-clock time is asserted.
"""
from __future__ import annotations

import json
import os
import random
import resource
import signal
import time

import pytest

from ulel_session import launch as L
from ulel_session import launch_cli
from ulel_session.outcome import assess, quality_from_diagnostics, session_quality

DT = 0.004


# ------------------------------------------------------------------------ verdict (pure)

def _q(**kw):
    q = dict.fromkeys(('complete', 'missing_samples', 'steps', 'deadline_misses', 'miss_rate',
                       'safe_steps', 'safe_steps_estop', 'watchdog_trips', 'rejected_inputs'))
    q.update(kw)
    return q


def test_safe_state_without_estop_fails_and_names_the_reason():
    fail, _ = assess(_q(steps=1000, safe_steps=40, safe_steps_estop=10), realtime=False,
                     max_miss_rate=0.01, dt=DT, safe_reason='watchdog: no command')
    assert len(fail) == 1 and '30 samples' in fail[0] and 'watchdog: no command' in fail[0]


def test_a_plant_latched_at_the_end_fails_even_without_a_sample_count():
    from ulel_session.outcome import latched_at_end
    v = {'bridge.safe': 'True', 'bridge.reason': 'SYNC deadline missed'}
    fail, _ = assess(_q(steps=750, safe_steps=0), realtime=True, max_miss_rate=0.01, dt=DT,
                     plant='hardware_bridge', latched=latched_at_end(v))
    assert fail == ['hardware_bridge ended in its safe state without an e-stop (latched: '
                    'SYNC deadline missed)']
    assert latched_at_end({'bridge.safe': 'False', 'limit_tripped': 'False'}) is None
    assert latched_at_end({'bridge.safe': 'True', 'bridge.reason': 'stopped'}) is None  # end
    assert latched_at_end({'bridge.safe': 'True', 'bridge.reason': 'deactivated'}) is None


def test_estop_alone_is_a_good_run_with_a_warning():
    fail, warn = assess(_q(steps=1000, safe_steps=25, safe_steps_estop=25), realtime=True,
                        max_miss_rate=0.01, dt=DT)
    assert fail == [] and any('e-stopped for 25 samples' in w for w in warn)


def test_miss_rate_threshold_applies_in_real_time_only():
    q = _q(steps=1000, deadline_misses=20, safe_steps=0)
    fail, _ = assess(q, realtime=True, max_miss_rate=0.01, dt=DT)
    assert len(fail) == 1 and '2 %' in fail[0] and '--max-miss-rate 1 %' in fail[0]
    fail, warn = assess(q, realtime=True, max_miss_rate=0.05, dt=DT)
    assert fail == [] and any('20 deadline misses' in w for w in warn)
    assert assess(q, realtime=False, max_miss_rate=0.01, dt=DT)[0] == []


def test_quality_block_preferred_diagnostics_fill_gaps_and_old_counters_map():
    diag = {'step': '500', 'deadline_misses': '7', 'safe_samples': '3', 'limit_samples': '2',
            'estop_samples': '4', 'watchdog_trips': '1', 'rejected': '0',
            'latency_s.p99': '0.0012'}
    q = quality_from_diagnostics(diag, DT)
    assert (q['steps'], q['deadline_misses'], q['safe_steps'], q['safe_steps_estop']) == \
        (500, 7, 9, 4)
    assert q['miss_rate'] == pytest.approx(7 / 500, rel=1e-12)
    # today's names win over the older counters
    q = quality_from_diagnostics(dict(diag, steps='600', safe_steps='5',
                                      safe_steps_estop='5'), DT)
    assert (q['steps'], q['safe_steps'], q['safe_steps_estop']) == (600, 5, 5)
    summary = {'quality': {'steps': 499, 'deadline_misses': 0, 'miss_rate': 0.0,
                           'complete': True, 'latency_p99_s': None}}
    q = session_quality(summary, diag, DT)
    assert (q['steps'], q['deadline_misses'], q['complete']) == (499, 0, True)
    assert q['latency_p99_s'] == pytest.approx(0.0012, rel=1e-12)     # gap filled
    assert q['safe_steps'] == 9


# ------------------------------------------------------------------------ flags

def test_live_flag_starts_live_view_outside_the_barrier(tmp_path):
    a = launch_cli.parser().parse_args(['--live', '--controller', 'classic'])
    assert a.live == launch_cli.LIVE_PORT
    assert launch_cli.parser().parse_args(['--live', '8799']).live == 8799
    s = L.session(tmp_path / 's', ['--controller', 'classic', '--duration', '1'],
                  live_port=8799)
    cmds = s.plan.commands
    names = list(cmds)
    assert names.index('live_view') < names.index('plant_sim')
    live = cmds['live_view']
    assert live[0].endswith('/live_view') and live[-2:] == ['-p', 'port:=8799']
    assert '--params-file' in live            # the session's files, like the recorder
    # not a start-barrier participant: nobody is told to wait for it
    assert not [x for argv in cmds.values() for x in argv if 'participants' in x]
    # not installed: one line, before anything starts
    nobin = tmp_path / 'nobin'            # every node script but live_view
    nobin.mkdir()
    for n in names:
        if n != 'live_view':
            (nobin / n).symlink_to(L.bin_dir() / n)
    s = L.session(tmp_path / 's2', ['--controller', 'classic'], live_port=8799, bins=nobin)
    with pytest.raises(L.UsageError, match='--live: the live_view node is not installed'):
        s.start()
    assert not (tmp_path / 's2' / 'pids').exists()


def test_session_info_carries_subject_operator_notes(tmp_path):
    s = L.session(tmp_path / 's', ['--controller', 'classic'],
                  info={'subject_id': 'S07', 'operator': "O'Neil", 'notes': 'a: b, "c"'})
    info = s.plan.info
    assert (info['subject_id'], info['operator'], info['notes']) == ('S07', "O'Neil",
                                                                     'a: b, "c"')
    assert info['controller'] == 'classic'
    assert L.session(tmp_path / 't', ['--controller', 'classic']).plan.info[
        'operator'] is None


# ------------------------------------------------------------------------ sessions

def _session(tmp_path, args, **kw):
    return L.session(tmp_path / 's', args, domain_id=int(os.environ['ROS_DOMAIN_ID']), **kw)


def test_estop_from_the_start_is_a_good_run_with_a_warning(tmp_path, capfd):
    """An e-stop is the operator's choice: the session still counts, and says so."""
    from std_msgs.msg import Bool

    from ulel_session import graph as G
    pubs = []

    def listen(node):          # latched, as an operator's `ros2 topic pub` of the contract
        pubs.append(node.create_publisher(Bool, G.ESTOP, G.LATCHED_QOS))
        pubs[0].publish(Bool(data=True))
    # the plant hears the stop once it has discovered the launcher's node (the start
    # barrier does not wait for an e-stop writer): a session long enough for discovery
    # (lockstep in containers runs 20 s in about 3 s of wall time: too short on a loaded
    # machine; 60 s is about 9 s)
    s = _session(tmp_path, ['--controller', 'classic', '--duration', '60'], listen=listen)
    res = s.run()
    assert res.exit_code == 0, (res.reason, capfd.readouterr().err)
    assert res.quality['safe_steps_estop'] > 0
    assert res.quality['safe_steps'] == res.quality['safe_steps_estop']
    assert any('e-stopped' in w for w in res.warnings)
    # the timeline of the session, in order (outcome.json phases_s)
    ph = json.loads((tmp_path / 's' / 'outcome.json').read_text())['phases_s']
    order = [k for k in ('prepared', 'spawned', 'running', 'ended', 'stopped', 'analyzed')
             if k in ph]
    assert {'prepared', 'spawned', 'ended', 'stopped', 'analyzed'} <= set(order), ph
    assert [ph[k] for k in order] == sorted(ph[k] for k in order), ph
    assert {f'exit {n}' for n in s.children.procs} <= set(ph), ph
    s.report(res, summary=False)
    assert 'DEGRADED run' in capfd.readouterr().err


@pytest.mark.realtime
def test_safe_state_from_a_stalled_controller_fails_the_session(tmp_path):
    """Real time: the controller frozen (SIGSTOP) for 0.4 s -> watchdog safe state -> exit 3."""
    state = {}

    def poll(sess):
        step = int(sess.listener.values.get('plant_sim', {}).get('step', 0) or 0)
        pid = sess.children.pids()['st_smc_controller']
        if 'stopped' not in state and step >= 100:
            os.kill(pid, signal.SIGSTOP)
            state['stopped'] = time.monotonic()
        elif 'stopped' in state and 'cont' not in state \
                and time.monotonic() - state['stopped'] > 0.4:
            os.kill(pid, signal.SIGCONT)
            state['cont'] = True
    s = _session(tmp_path, ['--controller', 'classic', '--duration', '3', '--realtime'],
                 record=False, poll=poll)
    try:
        res = s.run()
    finally:
        if 'stopped' in state and 'cont' not in state:
            os.kill(s.children.pids()['st_smc_controller'], signal.SIGCONT)
    assert 'cont' in state
    assert res.exit_code == L.EXIT_OUTCOME, res.reason
    assert 'plant_sim was in its safe state' in res.reason and 'without an e-stop' in res.reason
    assert json.loads((tmp_path / 's' / 'outcome.json').read_text())['exit_code'] == 3


@pytest.mark.realtime
def test_recorder_failing_in_real_time_leaves_the_control_running(tmp_path, capfd):
    """A recorder that cannot write (file-size limit = a full disk) mid-session: the
    plant runs every sample, the session is reported degraded (exit 1, naming it)."""
    s = _session(tmp_path, ['--controller', 'classic', '--duration', '4', '--realtime'],
                 rlimits={'session_recorder': {resource.RLIMIT_FSIZE: 60_000}})
    res = s.run()
    err = capfd.readouterr().err
    assert res.rc['session_recorder'] not in (0, 130, 143), (res.rc, err)
    assert res.rc['plant_sim'] == 0 and res.rc['st_smc_controller'] == 0, res.rc
    plant = res.diagnostics['plant_sim']
    assert int(plant['step']) == 1000                        # every sample integrated
    assert int(plant['out /joint_states']) >= 1000
    assert res.exit_code == L.EXIT_FAILED and res.degraded == ['session_recorder']
    assert 'degraded' in res.reason and 'the control' in err
    # the verdict of the control part still comes from the plant's own figures
    assert res.quality['steps'] == 1000


@pytest.mark.realtime
def test_sigint_at_random_moments_every_node_exits_cleanly(tmp_path):
    """50 SIGINTs, one per node process at a random moment of its session, 10
    recorded real-time sessions of 5 nodes. A third of the moments are a time after the
    spawn (imports, construction, start barrier), the rest a random step of the running
    session (0..500, up to its end), so every phase is hit whatever the machine's load.
    Every exit code is 0 or 130 and no log holds FATAL, Traceback or an invalid context."""
    rng = random.Random(11)
    bad, sent = [], 0
    for i in range(10):
        out = tmp_path / f's{i}'
        s = L.session(out, ['--controller', 'adaptive', '--duration', '2', '--realtime'],
                      domain_id=int(os.environ['ROS_DOMAIN_ID']), warm=(i == 0),
                      node_params={'*': {'diagnostics_period': 0.05}})
        try:
            s.start()
            rc, n_sent = _sigint_at_random_moments(s, list(s.children.procs), rng, 2.0, 500)
            sent += n_sent
        finally:
            s.close()
        bad += [(i, *b) for b in _unclean_exits(out, rc, lambda n: (0, 130))]
    assert sent == 50
    assert not bad, bad


def _sigint_at_random_moments(s, targets, rng, t_max, step_max):
    """SIGINT each of ``targets`` (children of the started session ``s``, one per
    process) at a random moment: a third of them a time after the spawn in ``[0, t_max]``
    s, the rest a step of the running session in ``[0, step_max]``; every one still
    pending at once when the plant has ended, after 120 s, or when a target is gone before
    the plant started (the session cannot run). Waits for every child; returns ``(exit
    code per child, signals sent)``."""
    at = {n: ('t', rng.uniform(0.0, t_max)) if rng.random() < 1 / 3
          else ('step', rng.randint(0, step_max)) for n in targets}
    sent = 0
    t0 = time.monotonic()
    while at:
        s.listener.spin(0.005)
        el = time.monotonic() - t0
        plant = s.listener.values.get('plant_sim', {})
        step = int(plant.get('step', -1)) if plant.get('started') == 'True' else -1
        over = not s.children.alive('plant_sim') or el > 120.0 or (
            step < 0 and any(not s.children.alive(n) for n in targets))
        for n in [n for n, (kind, x) in at.items()
                  if over or (el >= x if kind == 't' else step >= x)]:
            if s.children.alive(n):
                s.children.procs[n].send_signal(signal.SIGINT)
            sent += 1
            del at[n]
    s.children.wait_for(list(s.children.procs), 30.0, s._spin_quick)
    return {n: s.children.poll(n) for n in s.children.procs}, sent


def _unclean_exits(out, rc, ok):
    """``(node, code, log tail)`` of every child whose code is not in ``ok(node)`` or
    whose log holds FATAL, a Traceback or an invalid context."""
    bad = []
    for n, code in rc.items():
        log = (out / 'logs' / f'{n}.log').read_text(errors='replace')
        if code not in ok(n) or any(w in log for w in ('FATAL', 'Traceback',
                                                       'context is invalid')):
            bad.append((n, code, log[-600:]))
    return bad


def test_demo_keeps_a_previous_run(tmp_path):
    """Running the demo again moves the earlier run aside (never fails on it, never
    overwrites it); an empty or missing folder is left alone."""
    import os

    from ulel_session.demo import keep_previous
    out = tmp_path / 'demo'
    assert keep_previous(out) is None                 # nothing there
    out.mkdir()
    assert keep_previous(out) is None and out.is_dir()  # empty: used as it is
    (out / 'classic_good' / 'bag').mkdir(parents=True)
    (out / 'classic_good' / 'bag' / 'x.mcap').write_bytes(b'old')
    os.utime(out, (1_700_000_000, 1_700_000_000))
    first = keep_previous(out)
    assert first is not None and not out.exists()
    assert (first / 'classic_good' / 'bag' / 'x.mcap').read_bytes() == b'old'
    out.mkdir()
    (out / 'y').write_text('newer')
    os.utime(out, (1_700_000_000, 1_700_000_000))     # same stamp: a suffix, no clobber
    second = keep_previous(out)
    assert second != first and (second / 'y').read_text() == 'newer'
    assert (first / 'classic_good' / 'bag' / 'x.mcap').read_bytes() == b'old'


# ------------------------------------------------------------------------ --param

def _node_params(session):
    """``{node: {name: value}}`` each node gets from the ``-p`` pairs of its process's
    command line (``name:=value`` for every node of the process, ``node:name:=value``
    for that node), for every node (a container runs several)."""
    cmds = session.plan.commands
    out = {}
    for group in session.plan.groups:
        argv = cmds[group[0]]
        pairs = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == '-p']
        for node in group:
            mine = {}
            for pair in pairs:
                k, _, v = pair.partition(':=')
                who, sep, name = k.rpartition(':')
                if not sep:
                    mine[k] = v
                elif who == node:
                    mine[name] = v
            out[node] = mine
    return out


@pytest.mark.parametrize('compose', [True, False])
def test_param_flag_reaches_its_node_only(tmp_path, compose):
    params = {}
    for text in ('plant_sim:writer_policy=refuse_only', 'plant_sim:rt.thread=true',
                 '*:diagnostics_period=0.25', 'reference_generator:reference_lead=250'):
        node, name, value = L.parse_param(text)
        params.setdefault(node, {})[name] = value
    assert params['plant_sim'] == {'writer_policy': 'refuse_only', 'rt.thread': True}
    s = _session(tmp_path, ['--controller', 'adaptive', '--duration', '1'],
                 node_params=params, compose=compose)
    groups = s.plan.groups
    assert (['plant_sim', 'reference_generator'] in groups) is compose
    cmds = _node_params(s)
    assert cmds['plant_sim']['writer_policy'] == 'refuse_only'
    assert cmds['plant_sim']['rt.thread'] == 'true'
    assert cmds['reference_generator']['reference_lead'] == '250'
    for n in ('st_smc_controller', 'pso_gain_server', 'reference_generator'):
        assert 'writer_policy' not in cmds[n] and 'rt.thread' not in cmds[n]
    assert {c['diagnostics_period'] for c in cmds.values()} == {'0.25'}


def test_a_lockstep_session_steps_at_sched_fifo_and_its_recorder_receives_above_it(tmp_path):
    """Lockstep with ``rt.lockstep`` on: every node's executor at SCHED_FIFO (a container's at the
    highest of its nodes'), as each node's /diagnostics says in the bag; the bag complete."""
    res = _session(tmp_path, ['--controller', 'adaptive', '--duration', '2'],
                   node_params={'*': {'rt.lockstep': True},
                                'session_recorder': {'rt.lockstep_receive_priority': 60}}).run()
    assert res.exit_code == 0, res.reason
    summary = json.loads((tmp_path / 's' / 'summary.json').read_text())
    want = {'st_smc_controller': 45, 'pso_gain_server': 45, 'plant_sim': 50,
            'reference_generator': 50}
    for node, prio in want.items():
        v = summary['diagnostics'][node]
        if os.geteuid() == 0:
            assert f'SCHED_FIFO {prio}' in v['rt'], (node, v['rt'])
        else:                   # without the privilege: a warning, normal scheduling
            assert v['rt_warnings'], (node, v)
    assert summary['quality']['complete'] and summary['topics']['/joint_states'] == 500


def test_real_time_never_composes(tmp_path):
    groups = L.plan(['--controller', 'adaptive', '--duration', '1', '--realtime']).groups
    assert all(len(g) == 1 for g in groups)
    groups = L.plan(['--controller', 'classic', '--duration', '1']).groups
    assert ['st_smc_controller'] in groups           # no PSO: alone
    assert ['plant_sim', 'reference_generator'] == groups[-1]   # plant last


@pytest.mark.parametrize('text, why', [
    ('plant_sim:rt.thread=maybe', 'expected true or false'),
    ('plant_sim:watchdog_periods=0', 'must be >= 1'),
    ('plant_sim:reference_lead=3', 'not an option of plant_sim'),
    ('nobody:x=1', "unknown node 'nobody'"),
    ('*:no_such_option=1', 'not an option of any node'),
    ('plant_sim=1', 'expected NODE:NAME=VALUE'),
    ('plant_sim:writer_policy=[', 'not YAML'),
])
def test_param_flag_refuses_bad_input_with_a_reason(text, why):
    with pytest.raises(L.UsageError, match='--param') as exc:
        L.parse_param(text)
    assert why in str(exc.value)


def test_param_for_a_node_the_session_does_not_start_is_refused_before_any_start(
        tmp_path, capfd):
    rc = launch_cli.main(['--controller', 'classic', '--duration', '1', '--out', str(tmp_path / 's'),
                 '--param', 'pso_gain_server:rt.priority=30'])
    assert rc == L.EXIT_USAGE
    assert 'pso_gain_server is not started in this session' in capfd.readouterr().err
    assert not (tmp_path / 's' / 'pids').exists()


def test_sigint_to_lockstep_containers_at_random_moments_exits_cleanly(tmp_path):
    """The same for the two containers of a lockstep session (controller + PSO, plant +
    reference generator): 6 sessions, each container stopped at a random moment (start-up
    or a running step); each exits 0 or 130, both its nodes closed, no FATAL/Traceback."""
    rng = random.Random(5)
    bad = []
    for i in range(6):
        out = tmp_path / f's{i}'
        s = L.session(out, ['--controller', 'adaptive', '--duration', '4'], record=False,
                      domain_id=int(os.environ['ROS_DOMAIN_ID']), warm=(i == 0),
                      node_params={'*': {'diagnostics_period': 0.05,
                                         'lockstep_timeout': 2.0}})
        try:
            s.start()
            assert len(set(s.children.pids().values())) == 2
            procs = sorted({s.children.procs[n].pid: n for n in s.children.procs}.values())
            rc, sent = _sigint_at_random_moments(s, procs, rng, 1.5, 600)
        finally:
            s.close()
        assert sent == 2
        # 3: the plant's container saw the controller's go first (lockstep stall)
        bad += [(i, *b) for b in _unclean_exits(
            out, rc, lambda n: (0, 130, 3) if n in ('plant_sim', 'reference_generator')
            else (0, 130))]
    assert not bad, bad
