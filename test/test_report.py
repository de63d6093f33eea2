"""ulel-report: headless figures, report.md / index.html, CSV export, CLI errors."""
import csv
import struct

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
        out.append((label, tr, batch.summary_of(cfg, tr, wall)))
    return out


@pytest.fixture(scope='module')
def report_dir(sessions, tmp_path_factory):
    out = tmp_path_factory.mktemp('report')
    index = report.make_report(sessions, out, csv=True)
    assert index == out / 'index.html'
    return out


def test_backend_is_agg():
    import matplotlib
    assert matplotlib.get_backend().lower() == 'agg'


def test_every_figure_written(report_dir):
    assert len(report.FIGURES) == 8
    for name in report.FIGURES:
        p = report_dir / name
        assert p.is_file(), name
        (w, h), size = _png_size(p)
        assert w >= 800 and h >= 500, (name, w, h)
        assert size > 15_000, (name, size)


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
        assert head[0] == 'time_s'
        for col in ('q_shoulder', 'q_elbow', 'qd_shoulder', 'q_d_elbow', 'qdd_d_shoulder',
                    'e_shoulder', 'e_dot_elbow', 's_shoulder', 'z_elbow', 'u_shoulder',
                    'u_applied_elbow', 'd_shoulder', 'K1_1', 'K1_2', 'K2_1', 'K2_2', 'cost',
                    'increment_K2_2'):
            assert col in head, col
        assert len(head) == len(set(head)) == 1 + 2 * 2 + 3 * 2 + 7 * 2 + 4 + 1 + 4
        assert len(body) == len(tr.t)
        data = np.array(body, dtype=float)
        np.testing.assert_allclose(data[:, 0], tr.t, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(data[:, head.index('q_elbow')], tr.q[:, 1], rtol=1e-8)
        np.testing.assert_allclose(data[:, head.index('K2_1')], tr.gains[:, 2], rtol=1e-8)
        np.testing.assert_allclose(data[:, head.index('u_applied_shoulder')],
                                   tr.u_applied[:, 0], rtol=1e-8, atol=1e-12)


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
