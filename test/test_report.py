"""ulel-report: headless figures, report.md / index.html, CSV export, CLI errors."""
import csv
import struct

import matplotlib
import numpy as np
import pytest

from ulel_session import batch, report

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f'{path.name}: not a PNG'
    assert data[12:16] == b'IHDR'
    return struct.unpack('>II', data[16:24]), len(data)


@pytest.fixture(scope='module')
def sessions():
    out = []
    for label, ctrl, start in (('classic', 'classic', 'good'), ('adaptive/bad', 'adaptive', 'bad')):
        cfg = batch.session_config('paper', ctrl, 'none', duration=2.5, seed=0,
                                   initial_gains=start)
        tr, wall = batch.run(cfg)
        summ = batch.summary_of(cfg, tr, wall)
        summ['initial_gains_spec'] = start        # as ulel-batch / ulel-analyze store it
        out.append((label, tr, summ))
    return out


@pytest.fixture(scope='module')
def report_dir(sessions, tmp_path_factory):
    out = tmp_path_factory.mktemp('report')
    index = report.make_report(sessions, out, csv=True, mat=True)
    assert index == out / 'index.html'
    FIGS.update(report.FIGS)          # the figures of this report (later tests draw others)
    return out


FIGS = {}


def test_backend_is_agg():
    import matplotlib
    assert matplotlib.get_backend().lower() == 'agg'


def test_every_figure_written(report_dir, sessions):
    assert len(report.FIGURES) == 9
    for name in report.FIGURES:
        p = report_dir / name
        assert p.is_file(), name
        (w, h), size = _png_size(p)
        assert w >= 800 and h >= 500, (name, w, h)
    # what the figures plot, not only that they exist: Fig. 10 draws each session's applied
    # torque envelope in its own row, Fig. 4 the adaptive session's cost
    fig10 = FIGS['fig10_torques.png']
    for i, (label, tr, _) in enumerate(sessions):
        for j in range(2):
            ax = fig10.axes[2 * i + j]
            (line,) = ax.get_lines()
            te, ue = report.envelope(tr.t, tr.u_applied[:, j])
            np.testing.assert_array_equal(line.get_ydata(), ue)
            assert line.get_label() == label
    labels = [ln.get_label() for ln in FIGS['fig04_cost.png'].axes[0].get_lines()]
    assert 'adaptive/bad (bin mean)' in labels and not any('classic' in x for x in labels)


def test_markdown_and_html_reference_figures_and_numbers(report_dir, sessions):
    md = (report_dir / 'report.md').read_text()
    page = (report_dir / 'index.html').read_text()
    assert page.lstrip().startswith('<!DOCTYPE html>') and page.rstrip().endswith('</html>')
    for name in report.FIGURES:
        assert f']({name})' in md, name
        assert f'<img src="{name}"' in page, name
    for label, _, s in sessions:
        assert label in md and label in page
        for key in ('rms_e', 'rms_e_dot', 'max_abs_e', 'rms_u'):
            for v in s[key]:
                assert f'{v:.4g}' in md, (label, key, v)
                assert f'{v:.4g}' in page, (label, key, v)
        ph = s['phases']['passive']
        for v in ph['rms_e']:
            assert f'{v:.4g}' in md
    assert '| session | phase |' in md


def test_csv_columns_and_rows(report_dir, sessions):
    for label, tr, _ in sessions:
        p = report_dir / report.csv_name(label)
        assert p.is_file() and '/' not in p.name
        with open(p, newline='') as fh:
            rows = list(csv.reader(fh))
        head, body = rows[0], rows[1:]
        assert head[0] == 'time[s]'
        for col in ('q_shoulder[rad]', 'q_elbow[rad]', 'qdot_shoulder[rad/s]',
                    'qref_elbow[rad]', 'qdref_shoulder[rad/s]', 'qddref_shoulder[rad/s^2]',
                    'e_shoulder[rad]', 'edot_elbow[rad/s]', 's_shoulder[rad/s]',
                    'z_elbow[rad/s^2]', 'u_shoulder[N m]', 'u_applied_elbow[N m]',
                    'd_shoulder[rad/s^2]', 'K1_1[-]', 'K1_2[-]', 'K2_1[-]', 'K2_2[-]',
                    'cost[-]', 'increment_K2_2[-]'):
            assert col in head, col
        # one naming: no q_d / qd ambiguity left
        assert not any(h.startswith(('qd_', 'q_d_', 'qd_d', 'qdd_d')) for h in head)
        assert len(head) == len(set(head)) == 1 + 2 * 2 + 3 * 2 + 7 * 2 + 4 + 1 + 4
        assert len(body) == len(tr.t)
        data = np.array(body, dtype=float)
        np.testing.assert_allclose(data[:, 0], tr.t, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(data[:, head.index('q_elbow[rad]')], tr.q[:, 1], rtol=1e-8)
        np.testing.assert_allclose(data[:, head.index('qdot_shoulder[rad/s]')], tr.qd[:, 0],
                                   rtol=1e-8, atol=1e-14)
        np.testing.assert_allclose(data[:, head.index('qref_shoulder[rad]')],
                                   tr.ref[:, 0, 0], rtol=1e-8)
        np.testing.assert_allclose(data[:, head.index('K2_1[-]')], tr.gains[:, 2], rtol=1e-8)
        np.testing.assert_allclose(data[:, head.index('u_applied_shoulder[N m]')],
                                   tr.u_applied[:, 0], rtol=1e-8, atol=1e-12)


def test_mat_export_holds_every_series(report_dir, sessions):
    from scipy.io import loadmat
    for label, tr, _ in sessions:
        m = loadmat(report_dir / (report.csv_name(label)[:-4] + '.mat'))
        np.testing.assert_array_equal(m['time'].ravel(), tr.t)
        np.testing.assert_array_equal(m['q'], tr.q)
        np.testing.assert_array_equal(m['qdot'], tr.qd)
        np.testing.assert_array_equal(m['qref'], tr.ref[:, 0])
        np.testing.assert_array_equal(m['gains'], tr.gains)
        np.testing.assert_array_equal(m['u_applied'], tr.u_applied)
        assert str(m['units']['qdot'][0, 0][0]) == 'rad/s'
        assert str(m['info']['label'][0, 0][0]) == label


def test_envelope_keeps_extremes_and_bounds_points():
    t = np.arange(100_001) * 1e-3
    y = np.sin(t) + 0.3 * (-1.0) ** np.arange(len(t))
    y[500:700] = np.nan
    tt, yy = report.envelope(t, y, 5000)
    assert len(tt) <= 5000
    assert np.all(np.diff(tt) >= 0)
    assert np.nanmax(yy) == np.nanmax(y) and np.nanmin(yy) == np.nanmin(y)
    ts, ys = report.decimate(t, y, 5000)
    assert len(ts) <= 5000 and ts[0] == t[0] and ts[-1] == t[-1]


def test_cli_batch_end_to_end(tmp_path, capsys):
    out = tmp_path / 'r'
    rc = report.main(['--batch', 'classic:good', '--batch', 'adaptive:good', '--duration', '2',
                      '--out', str(out), '--csv', '--label', 'C', '--label', 'A/good'])
    assert rc == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1] == str((out / 'index.html').resolve())
    assert (out / 'C.csv').is_file() and (out / 'A_good.csv').is_file()
    assert (out / 'summary_table.csv').is_file() and (out / 'summary_table.tex').is_file()
    assert all((out / f).is_file() for f in report.FIGURES)


@pytest.mark.parametrize('argv_extra, needle', [
    (['/nonexistent/session_dir'], 'no such file'),
    (['--batch', 'pid:good'], 'controller'),
    (['--batch', 'classic:good', '--label', 'a', '--label', 'b'], '--label'),
    ([], 'no input'),
])
def test_cli_errors_exit_2_one_line(tmp_path, capsys, argv_extra, needle):
    rc = report.main(argv_extra + ['--duration', '0.1', '--out', str(tmp_path / 'o')])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ulel-report: error:") and needle in err[0]
    assert not any('Traceback' in line for line in err)
    assert not (tmp_path / 'o').exists()            # no empty --out folder left behind


def test_cli_not_a_bag(tmp_path, capsys):
    d = tmp_path / 'session'
    d.mkdir()
    (d / 'notes.txt').write_text('hello')
    f = tmp_path / 'file.txt'
    f.write_text('x')
    for p in (d, f):
        assert report.main([str(p), '--out', str(tmp_path / 'o')]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and 'not a bag' in err[0]


def test_cli_broken_bag_is_one_line(tmp_path, capsys):
    d = tmp_path / 'bagdir'
    d.mkdir()
    (d / 'metadata.yaml').write_text('rosbag2_bagfile_information: {}\n')
    (d / 'session_0.mcap').write_bytes(b'\x89MCAP0\r\n garbage')
    assert report.main([str(d), '--out', str(tmp_path / 'o')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith('ulel-report: error:') and 'Traceback' not in ''.join(err)


def test_cli_bag_session_dir(tmp_path, sessions, capsys):
    """A session directory holding a recorded bag (ulel-batch layout) gives the same numbers."""
    try:
        from ulel_session.batch_bag import write_trace_bag
        from ulel_session import bag_trace  # noqa: F401
    except ImportError as exc:  # pragma: no cover - the bag layer is another module
        pytest.skip(f'bag layer not available: {exc}')
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=1.0, seed=0)
    tr, wall = batch.run(cfg)
    summ = batch.summary_of(cfg, tr, wall)
    sess = tmp_path / 'adaptive_run'
    write_trace_bag(str(sess / 'bag'), cfg, tr)
    out = tmp_path / 'rep'
    assert report.main([str(sess), '--out', str(out)]) == 0
    md = (out / 'report.md').read_text()
    assert 'adaptive_run' in md
    for v in summ['rms_e'] + summ['rms_e_dot']:
        assert f'{v:.4g}' in md
    assert all((out / f).is_file() for f in report.FIGURES)


# --------------------------------------------------------------------------- what is drawn

def _session(ctrl, start, duration=2.5, seed=0, label=None):
    cfg = batch.session_config('paper', ctrl, 'none', duration=duration, seed=seed,
                               initial_gains=start)
    tr, wall = batch.run(cfg)
    summ = batch.summary_of(cfg, tr, wall)
    summ['initial_gains_spec'] = start
    return (label or (ctrl if ctrl == 'classic' else f'{ctrl}/{start}'), tr, summ)


@pytest.fixture(scope='module')
def three(sessions):
    return sessions + [_session('shtessel', 'good')]


@pytest.mark.parametrize('fig, joint, row', [('fig06_position_shoulder.png', 0, 0),
                                             ('fig07_position_elbow.png', 1, 0),
                                             ('fig09_velocity_elbow.png', 1, 1)])
def test_reference_is_drawn_on_top_dashed(report_dir, sessions, fig, joint, row):
    f = FIGS[fig]
    ax = f.axes[0]
    lines = ax.get_lines()
    (ref,) = [ln for ln in lines if ln.get_gid() == 'reference']
    tr = sessions[0][1]
    tt, rr = report.decimate(tr.t, tr.ref[:, row, joint])
    np.testing.assert_array_equal(ref.get_xdata(), tt)
    np.testing.assert_array_equal(ref.get_ydata(), rr)
    assert ref.get_linestyle() not in ('-', 'solid')
    assert all(ref.get_zorder() > ln.get_zorder() for ln in lines if ln is not ref)
    # each tracked line is its session's measured series
    attr = 'q' if row == 0 else 'qd'
    for label, tr, _ in sessions:
        (ln,) = [x for x in lines if x.get_label() == label]
        np.testing.assert_array_equal(ln.get_ydata(),
                                      report.decimate(tr.t, getattr(tr, attr)[:, joint])[1])


def test_error_panel_symlog_shows_steady_state_and_edges(report_dir, sessions):
    from ulel_sim.scenarios import phase_masks
    f = FIGS['fig06_position_shoulder.png']
    ax_e = f.axes[1]
    assert ax_e.get_yscale() == 'symlog'
    lt = ax_e.yaxis.get_transform().linthresh
    for label, tr, _ in sessions:
        (ln,) = [x for x in ax_e.get_lines() if x.get_label() == label]
        np.testing.assert_array_equal(ln.get_ydata(), report.envelope(tr.t, tr.e[:, 0])[1])
        # the steady-state error of every session reaches the linear band's edge or beyond:
        # on a linear axis scaled to the edge spikes it would be a flat line at zero
        steady = np.abs(tr.e[phase_masks(tr.t)['passive'], 0])
        assert np.percentile(steady, 90) >= lt * (1 - 1e-12)
    assert lt > 0


def test_colours_fixed_per_controller_whatever_the_order(three, tmp_path):
    want = {'classic': report.CONTROLLER_COLORS['classic'],
            'adaptive/bad': report.CONTROLLER_COLORS['adaptive/bad'],
            'shtessel/good': report.CONTROLLER_COLORS['shtessel']}
    assert len(set(want.values())) == 3
    for order in (three, three[::-1], [three[1], three[2], three[0]]):
        out = tmp_path / f'o{id(order)}'
        out.mkdir()
        report.fig_tracking(order, out / 'f.png', 0, 'position', 6)
        lines = report.FIGS['f.png'].axes[0].get_lines()
        got = {ln.get_label(): matplotlib.colors.to_hex(ln.get_color()) for ln in lines
               if ln.get_gid() != 'reference'}
        assert got == want
        report.fig_rms(order, out / 'r.png')
        bars = [p for p in report.FIGS['r.png'].axes[0].patches]
        by_gid = {p.get_gid(): matplotlib.colors.to_hex(p.get_facecolor()) for p in bars}
        assert by_gid == {f'rms:{k}': v for k, v in want.items()}
    # paper variants and unknown names: fixed, never by position
    assert report.color_of('adaptive_paper/good') == report.CONTROLLER_COLORS[
        'adaptive_paper/good'] != report.color_of('adaptive/good')
    assert report.color_of('my_controller/x') == report.color_of('my_controller/x')


def test_fig5_window_labels_above_every_trace(tmp_path):
    s = [_session('adaptive', 'bad', duration=45.0), _session('classic', 'good', 45.0)]
    report.fig_gains(s, tmp_path / 'g.png')
    f = report.FIGS['g.png']
    n_labels = 0
    for ax in f.axes[:2]:
        texts = [t for t in ax.texts if t.get_gid() == 'phase-label']
        assert {t.get_text() for t in texts} == {'resistive'}   # 45 s: the first window
        top = max(np.nanmax(ln.get_ydata()) for ln in ax.get_lines())
        for t in texts:
            # the label's top-left corner in data coordinates, and its height in pixels
            f.canvas.draw()
            bb = t.get_window_extent().transformed(ax.transData.inverted())
            assert bb.y0 > top, (t.get_text(), bb.y0, top)
            n_labels += 1
    assert n_labels == 2


def test_error_smoothness_figure_plots_every_session(three, tmp_path):
    extra = _session('adaptive', 'bad', seed=1, label='adaptive/bad s1')
    s = three + [extra]
    report.fig_error_smoothness(s, tmp_path / 'es.png')
    f = report.FIGS['es.png']
    for j, ax in enumerate(f.axes[:2]):
        pts = {c.get_gid(): c.get_offsets()[0] for c in ax.collections
               if str(c.get_gid()).startswith('session:')}
        assert set(pts) == {f'session:{lab}' for lab, _, _ in s}
        for lab, _, summ in s:
            np.testing.assert_allclose(pts[f'session:{lab}'], [summ['tv_u'][j],
                                                              summ['rms_e'][j]], rtol=1e-12)
        assert ax.get_xscale() == 'log' and ax.get_yscale() == 'log'
    # a group of two sessions is drawn at its mean
    grp = [c for c in f.axes[0].get_lines() if c.get_gid() == 'group:adaptive/bad']
    assert grp
    np.testing.assert_allclose(grp[0].get_xdata()[0],
                               np.mean([three[1][2]['tv_u'][0], extra[2]['tv_u'][0]]),
                               rtol=1e-12)


# --------------------------------------------------------------------------- quality

def test_quality_table_and_warning_for_an_incomplete_session(sessions, tmp_path):
    from ulel_session.analysis import quality
    bad = dict(sessions[1][2])
    bad['quality'] = quality({'plant_sim': {'steps': 500.0, 'deadline_misses': 5.0,
                                            'latency_s.p99': 0.0021, 'safe_steps': 25.0,
                                            'watchdog_trips': 2.0, 'rejected': 3.0}},
                             complete=False, missing_samples=4, dt=0.004)
    bad['sources'] = {'torque_applied': 'bag (/joint_states effort) + plant record (4 '
                                        'samples the bag lacks)'}
    ss = [sessions[0], (sessions[1][0], sessions[1][1], bad)]
    report.make_report(ss, tmp_path)
    md = (tmp_path / 'report.md').read_text()
    page = (tmp_path / 'index.html').read_text()
    warn = [ln for ln in md.splitlines() if 'WARNING' in ln]
    assert len(warn) == 1 and 'adaptive/bad' in warn[0] and 'incomplete' in warn[0]
    assert '4 samples missing' in warn[0] and '2 watchdog trips' in warn[0]
    assert 'class="warning"' in page and 'incomplete' in page
    row = next(ln for ln in md.splitlines() if ln.startswith('| adaptive/bad | NO |'))
    cells = [c.strip() for c in row.strip('|').split('|')]
    assert cells == ['adaptive/bad', 'NO', '4', '5', '1 %', '2.1', '0.1', '2', '3',
                     'bag (/joint_states effort) + plant record (4 samples the bag lacks)']


def test_quality_missing_figures_are_null_not_a_crash():
    from ulel_session.analysis import QUALITY_KEYS, quality
    q = quality({'plant_sim': {'deadline_misses': 3.0, 'safe_state': 'False'}})
    assert list(q) == list(QUALITY_KEYS)
    assert q['deadline_misses'] == 3 and q['miss_rate'] is None and q['steps'] is None
    assert all(q[k] is None for k in QUALITY_KEYS if k != 'deadline_misses')
    # a bag recorded before the plant had steps/safe_steps keys: its older names are read
    q = quality({'plant_sim': {'deadline_misses': 3.0, 'step': 300.0, 'safe_samples': 6.0}},
                dt=0.004)
    assert q['steps'] == 300 and q['miss_rate'] == 0.01 and q['safe_steps'] == 6
    q = quality({'hardware_bridge': {'steps': 1000.0, 'deadline_misses': 10.0,
                                     'safe_steps': 250.0, 'rejected': 1.0},
                 'st_smc_controller': {'rejected': 2.0}}, complete=True, dt=0.004)
    assert q['miss_rate'] == 0.01 and q['safe_time_s'] == 1.0 and q['rejected_inputs'] == 3
    assert q['complete'] is True


# --------------------------------------------------------------------------- many sessions

@pytest.fixture(scope='module')
def sweep_json(tmp_path_factory):
    d = tmp_path_factory.mktemp('sweep')
    path = d / 'sweep.json'
    assert batch.main(['--sweep', '--controller', 'classic,adaptive', '--seed', '0,1',
                       '--duration', '0.5', '--jobs', '2', '--out', str(path),
                       '--quiet']) == 0
    return path


def test_report_of_a_sweep_json_mean_std_csv_and_latex(sweep_json, tmp_path, capsys):
    import json
    out = tmp_path / 'rep'
    assert report.main([str(sweep_json), '--out', str(out)]) == 0
    capsys.readouterr()
    runs = json.loads(sweep_json.read_text())['runs']
    ad = [r for r in runs if r['controller'] == 'adaptive']
    with open(out / 'summary_table.csv', newline='') as fh:
        rows = list(csv.DictReader(fh))
    row = next(r for r in rows if r['group'] == 'adaptive/good' and r['scope'] == 'overall')
    assert row['n'] == '2'
    np.testing.assert_allclose(float(row['rms_e_shoulder_mean[rad]']),
                               np.mean([r['rms_e'][0] for r in ad]), rtol=1e-12)
    np.testing.assert_allclose(float(row['tv_u_elbow_std[N m]']),
                               np.std([r['tv_u'][1] for r in ad]), rtol=1e-12)
    tex = (out / 'summary_table.tex').read_text()
    assert r'\begin{tabular}' in tex and r'\end{tabular}' in tex
    line = next(ln for ln in tex.splitlines() if ln.startswith('adaptive/good'))
    m = np.mean([r['rms_e'][0] for r in ad]) * 1e3
    assert f'${m:.3f} \\pm' in line and line.count('&') == 1 + 2 * 4
    md = (out / 'report.md').read_text()
    assert 'Mean ± std per controller/start' in md
    # no traces in a sweep JSON: tables and Figs. 11-12 only
    assert (out / 'fig12_error_smoothness.png').is_file()
    assert not (out / 'fig06_position_shoulder.png').exists()
    pts = [c for c in report.FIGS['fig12_error_smoothness.png'].axes[0].collections
           if str(c.get_gid()).startswith('session:')]
    assert len(pts) == len(runs) == 4


def test_report_reads_mcap_file_and_bag_folder(tmp_path, capsys):
    from ulel_session.batch_bag import write_trace_bag
    lab, tr, summ = _session('classic', 'good', duration=0.5)
    cfg = batch.session_config('paper', 'classic', 'none', duration=0.5, seed=0)
    write_trace_bag(str(tmp_path / 's' / 'bag'), cfg, tr)
    mcap = next((tmp_path / 's' / 'bag').glob('*.mcap'))
    for inp in (tmp_path / 's', tmp_path / 's' / 'bag', mcap):
        label, tr2, s2 = report.load_session_dir(inp)
        assert label == 's' and s2['rms_e'] == summ['rms_e'], inp
        np.testing.assert_array_equal(tr2.q, tr.q)
    out = tmp_path / 'r'
    assert report.main([str(mcap), '--out', str(out), '--label', 'x']) == 0
    capsys.readouterr()
    assert f'{summ["rms_e"][0]:.4g}' in (out / 'report.md').read_text()


def test_out_checked_before_any_work(tmp_path, capsys):
    f = tmp_path / 'file'
    f.write_text('x')
    for out in (f, f / 'sub'):
        assert report.main(['--batch', 'classic:good', '--duration', '0.1', '--out',
                            str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and '--out' in err and 'running batch' not in err
