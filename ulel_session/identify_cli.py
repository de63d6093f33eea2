"""``ulel-identify SESSION... --out FILE.yaml [--validate SESSION]``: the arm's base parameters
from recorded sessions, as a parameter file the controller and the PSO take their model from.

Each SESSION is a session folder, a bag folder or a ``.mcap`` (graph, bridge or
``ulel-batch --bag`` sessions alike: the analysis reads the bag only). The method is
:mod:`ulel_ident.identify` (module docstring): the momentum form by default, the filtered
derivative form with ``--method derivative``; ordinary then per-joint weighted least squares,
each parameter's relative standard deviation, physical consistency (a constrained solve when
violated), validation on ``--validate`` or on the last quarter of the first session held out.
Writes FILE.yaml (``model.source: identified`` and the ``identified`` section, with
provenance) and a Markdown report with a figure beside it. Bad input (no excitation, too
short, only safe states, mostly saturated, not a session): one line on stderr, exit 2,
nothing written.
"""
from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from . import cli
from . import config as C
from . import factory
from .provenance import software_version, start_fields

PROG = 'ulel-identify'
#: share of the first session held out for validation when --validate is not given
HOLDOUT = 0.25
JOINTS = ('shoulder', 'elbow')


def _digest(bag: Path) -> str:
    """``sha256:<hex>`` over the bag's .mcap files (sorted by name)."""
    h = hashlib.sha256()
    files = [bag] if bag.is_file() else sorted((bag if bag.is_dir() else bag.parent)
                                               .glob('*.mcap'))
    for f in files:
        with open(f, 'rb') as fh:
            for block in iter(lambda: fh.read(1 << 20), b''):
                h.update(block)
    return 'sha256:' + h.hexdigest()


def samples_of(tr, info: dict, name: str):
    """:class:`ulel_ident.identify.Samples` of a decoded session.

    Saturated: the applied torque at the plant's limit (session info ``torque_limit``).
    Safe state: the applied torque is not the controller's command (clipped to the limit,
    delayed by the plant's ``command_delay_samples``; the bridge's one SYNC is tried too).
    A disturbance the scenario applied is taken into account by its unit.
    """
    from ulel_ident.identify import IdentError, Samples
    dt = float(info.get('dt') or 0.004)
    applied = np.asarray(tr.u_applied, dtype=float)
    lim = np.asarray(info.get('torque_limit') or [np.inf, np.inf], dtype=float)
    sat = np.any(np.abs(applied) >= 0.999 * lim, axis=1)
    cmd = np.clip(np.asarray(tr.u, dtype=float), -lim, lim)
    tol = 0.02 * np.minimum(lim, 50.0) + 0.05 * np.abs(cmd)
    best = None
    for delay in sorted({int(info.get('command_delay_samples') or 0), 0, 1, 2}):
        exp = np.vstack([np.zeros((delay, 2)), cmd[:len(cmd) - delay]]) if delay else cmd
        off = np.any(np.abs(applied - exp) > tol, axis=1) & np.all(np.isfinite(exp), axis=1)
        if best is None or off.sum() < best.sum():
            best = off
    tau = applied.copy()
    acc = np.zeros_like(tau)
    d = np.asarray(tr.d, dtype=float)
    if np.any(np.nan_to_num(d) != 0.0):
        kind = info.get('disturbance_kind')
        if kind == 'torque':
            tau = tau + np.nan_to_num(d)
        elif kind == 'acceleration':
            acc = np.nan_to_num(d)
        else:
            raise IdentError(f'{name}: the session applied a disturbance of unknown unit (no '
                             f'disturbance_kind in its session info); record the excitation '
                             f'scenario (no disturbance)')
    return Samples(dt, np.asarray(tr.q, dtype=float), np.asarray(tr.qd, dtype=float), tau,
                   sat, best, acc, name)


def _load(path, say):
    """``(bag, Samples, info, source)`` of one session; ``source`` says where its samples
    came from: the bag, or the bag and the plant's own record (``plant_record.bin``, which
    ``ulel-analyze``'s loader merges in where the bag lacks a sample; there the controller's
    command is unknown, so the record's supervisor mode tells a safe state)."""
    from . import analyze_cli
    say(f'reading {path}')
    bag, tr, info = analyze_cli.load(path)
    smp = samples_of(tr, info, str(path))
    acc = info.get('plant_record')
    filled = int((acc or {}).get('filled_from_record', {}).get('u_applied', 0))
    if not filled:
        return bag, smp, info, 'bag'
    from ulel_sim.plant_record import COL, SAFE_MODE_NAMES, read_plant_record
    rec, head = read_plant_record(acc['path'])
    modes = list(head.get('modes') or ())
    k = rec[:, COL['k']].astype(np.int64)
    code = rec[:, COL['mode']].astype(int)
    safe = np.array([0 <= c < len(modes) and modes[c] in SAFE_MODE_NAMES for c in code],
                    dtype=bool)
    ok = (k >= 0) & (k < len(smp.safe))
    smp.safe[k[ok][safe[ok]]] = True
    src = (f'bag + plant record ({filled} of {len(smp.q)} samples of the applied torque '
           f'from {acc["path"]})')
    say(f'{path}: {src}')
    return bag, smp, info, src


def _report(md: Path, png: Path, res: dict, val_prep, theta) -> None:
    """The Markdown report and its figure (measured against predicted torque)."""
    # a Figure on the Agg canvas, without pyplot (its import is a third of matplotlib's)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from ulel_ident import regressor as reg
    pred = val_prep.y @ theta
    fig = Figure(figsize=(9, 5.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 1, sharex=True)
    for j, ax in enumerate(axes):
        m = val_prep.joint == j
        ax.plot(val_prep.t[m], val_prep.tau[m], '.', ms=3, label='measured (filtered)')
        ax.plot(val_prep.t[m], pred[m], '.', ms=2, label='predicted Y theta')
        v = res['validation'][JOINTS[j]]
        ax.set_ylabel(f'{JOINTS[j]} torque (N m)')
        ax.set_title(f'{JOINTS[j]}: RMS error {v["rms_error"]:.3g} N m '
                     f'({v["percent"]:.2f} % of RMS torque)', fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel('time in the validation session (s)')
    # fixed margins: tight_layout measures every text first (a tenth of the report's CPU)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.09, top=0.94, hspace=0.32)
    fig.savefig(png, dpi=110)
    lines = [f'# Identification report ({res["date"]})', '',
             f'Inputs: {", ".join(res["sessions"])}; validation: {res["validation_source"]}.',
             f'Samples from: {"; ".join(res["sources"])}; {res["counts"].get("missing", 0)} '
             f'missing samples left out with their neighbourhood.',
             f'Method: {res["method"]}.', '',
             f'Column-scaled condition number of the regressor: {res["condition"]:.4g} '
             f'({res["rows"]} rows); residual std per joint (OLS): '
             f'{res["sigma"][0]:.3g}, {res["sigma"][1]:.3g} N m.', '',
             '| parameter | unit | estimate | std | rel. std | OLS |',
             '|---|---|---|---|---|---|']
    for i, n in enumerate(reg.BASE_NAMES):
        rel = res['std'][i] / abs(res['theta'][i]) if res['theta'][i] else float('inf')
        lines.append(f'| {n} | {reg.BASE_UNITS[i]} | {res["theta"][i]:.6g} | '
                     f'{res["std"][i]:.3g} | {rel:.3g} | {res["theta_ols"][i]:.6g} |')
    lines += ['', '**Physical consistency** (M(q) positive definite at every elbow angle, '
              'friction >= 0): ' + ('violated by the weighted least-squares estimate ('
                                    + '; '.join(res['violations']) + '); the estimate above '
                                    'is the constrained solve (SLSQP under those constraints)'
                                    if res['violations'] else 'holds.'), '',
              '| joint | validation rows | RMS error (N m) | RMS torque (N m) | error % |',
              '|---|---|---|---|---|']
    for j in JOINTS:
        v = res['validation'][j]
        lines.append(f'| {j} | {v["rows"]} | {v["rms_error"]:.4g} | {v["rms_torque"]:.4g} | '
                     f'{v["percent"]:.3g} |')
    lines += ['', f'![measured against predicted torque]({png.name})', '',
              f'Use it: `--config {res["out"]}` (ulel-batch, session.sh) or '
              f'`--params-file {res["out"]}` (any node).', '']
    cli.write_text_atomic(md, '\n'.join(lines))


def run(args, say) -> dict:
    """Identify; returns the result dict (raises CliError / IdentError on bad input)."""
    from ulel_ident import identify as I
    out = cli.check_out_file('--out', args.out)
    if out.suffix not in ('.yaml', '.yml'):
        raise cli.CliError(f'--out {out}: expected a .yaml file name')
    md = Path(args.report) if args.report else out.with_suffix('.md')
    cli.check_out_file('--report', md, '.md')
    for p in args.config or ():
        cli.check_in_text('--config', p)
    cfg = factory.load_config([C.config_dir() / 'ulel.yaml'] + list(args.config or ()),
                        C.parse_set(args.set))
    like = factory.model_params(cfg)
    consts = (like.l1, like.g, like.v_eps)
    if args.cutoff is None:
        args.cutoff = I.CUTOFFS_HZ[args.method]
    cutoff = args.cutoff if args.cutoff > 0 else None
    if args.method == 'derivative' and cutoff is None:
        raise cli.CliError('--cutoff: the derivative method needs a cut-off > 0 Hz')
    loaded = [_load(p, say) for p in args.sessions]
    train = [s for _, s, _, _ in loaded]
    sources = [src for _, _, _, src in loaded]
    if args.validate:
        vbag, val, _, vs = _load(args.validate, say)
        vsrc = str(args.validate)
        sources.append(vs)
        digests = [_digest(b) for b, _, _, _ in loaded] + [_digest(vbag)]
    else:
        first = train[0]
        cut = int(round(len(first.q) * (1.0 - HOLDOUT)))
        val = first.part(cut, len(first.q))
        train[0] = first.part(0, cut)
        vsrc = f'the last {100 * HOLDOUT:.0f} % of {args.sessions[0]} (held out)'
        digests = [_digest(b) for b, _, _, _ in loaded]
    kw = dict(cutoff_hz=cutoff, window=args.window, v_min=args.v_min)
    f, prep = I.identify(train, consts, method=args.method, progress=say, **kw)
    say('validating')
    vprep = I.rows_of(val, consts, args.method, f.theta, **kw)
    if len(vprep.tau) == 0:
        raise I.IdentError(f'--validate {vsrc}: no usable validation rows (too short or '
                           f'not excited)')
    vres = I.validate(vprep, f.theta)
    method = (f'{args.method} form, ' + (f'zero-phase Butterworth low-pass at {cutoff:g} Hz'
                                        if cutoff else 'no filter')
              + (f', windows of {args.window} samples' if args.method == 'momentum'
                 and not cutoff else '')
              + f', rows slower than {args.v_min:g} rad/s left out; weighted least squares '
              + ('(constrained)' if f.constrained else ''))
    date = start_fields()['start_time']
    res = {'theta': f.theta.tolist(), 'std': f.std.tolist(), 'theta_ols': f.theta_ols.tolist(),
           'sigma': f.sigma.tolist(), 'condition': f.condition, 'rows': f.rows,
           'violations': f.violations, 'validation': vres, 'validation_source': vsrc,
           'sessions': [str(p) for p in args.sessions], 'digests': digests, 'date': date,
           'method': method.strip(), 'out': str(out), 'counts': prep.counts,
           'sources': sources}
    fit = (f'condition {f.condition:.4g}; rows {f.rows}; validation RMS error '
           + ', '.join(f'{j} {vres[j]["rms_error"]:.4g} N m ({vres[j]["percent"]:.3g} %)'
                       for j in JOINTS)
           + f'; samples from: {"; ".join(sources)}')
    doc = {'/**': {'ros__parameters': {
        'model': {'source': 'identified'},
        'identified': {
            'theta': [float(x) for x in f.theta], 'std': [float(x) for x in f.std],
            'constants': [float(x) for x in consts],
            'sessions': '; '.join(res['sessions'] + ([f'validate: {args.validate}']
                                                     if args.validate else [])),
            'digests': '; '.join(digests), 'date': date,
            'method': res['method'] + f'; {software_version()}', 'fit': fit}}}}
    header = ('# Identified nominal model (ulel-identify): the controller and the PSO take '
              'their model from\n# the identified section (model.source: identified). Base '
              'parameters in the order\n# ZZ1R, ZZ2R, MX1R, MY1, MX2, MY2, fv1, fv2, fd1, fd2 '
              '(ulel_ident/regressor.py).\n')
    text = header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)
    # the file must be what every consumer accepts: load it through the schema first
    tmp_cfg = C.defaults()
    C.merge_params(tmp_cfg, C.load_yaml(text)['/**']['ros__parameters'], where=f'{out}: ')
    factory.nominal_params(tmp_cfg)
    say(f'writing {out} and {md}')
    for p in (out, md):
        p.parent.mkdir(parents=True, exist_ok=True)
    png = md.with_suffix('.png')
    _report(md, png, res, vprep, f.theta)
    cli.write_text_atomic(out, text)
    res['report'] = str(md)
    return res


def parse_args(argv=None):
    """The command line of ``ulel-identify`` (exits 2 with one line on a bad one)."""
    from ulel_ident import identify as I
    ap = cli.Parser(prog=PROG, description=__doc__.split('\n')[0])
    ap.add_argument('sessions', nargs='+', metavar='SESSION',
                    help='session folder, bag folder or .mcap (one or several)')
    ap.add_argument('--out', required=True, metavar='FILE.yaml',
                    help='the identified parameter file to write')
    ap.add_argument('--validate', metavar='SESSION',
                    help='validation session (default: the last quarter of the first one)')
    ap.add_argument('--method', choices=I.METHODS, default='momentum')
    ap.add_argument('--cutoff', type=float, default=None, metavar='HZ',
                    help='zero-phase low-pass cut-off (default: '
                         + ', '.join(f'{v:g} Hz for {k}' for k, v in I.CUTOFFS_HZ.items())
                         + '; 0: none, for exact measurements, momentum method only)')
    ap.add_argument('--window', type=int, default=I.WINDOW,
                    help='momentum method without filter: samples per equation')
    ap.add_argument('--v-min', type=float, default=I.V_MIN, dest='v_min',
                    help=f'rows slower than this are left out (default {I.V_MIN:g} rad/s)')
    ap.add_argument('--config', action='append', metavar='FILE',
                    help='parameter file with the exoskeleton model (default config/ulel.yaml)')
    ap.add_argument('--set', action='append', metavar='SECTION.KEY=VALUE')
    ap.add_argument('--report', metavar='FILE.md', help='report (default: FILE.md beside --out)')
    ap.add_argument('--quiet', action='store_true', help='no progress lines on stderr')
    return ap.parse_args(argv)


def main(argv=None):
    from ulel_ident import identify as I
    args = parse_args(argv)
    t0 = time.monotonic()

    def say(text):
        if not args.quiet:
            print(f'{PROG}: {text} ({time.monotonic() - t0:.1f} s)', file=sys.stderr,
                  flush=True)

    try:
        res = run(args, say)
    except (cli.CliError, I.IdentError, C.ConfigError) as exc:
        return cli.fail(PROG, exc)
    except Exception as exc:  # noqa: BLE001 - never a traceback for a bad input
        return cli.fail(PROG, f'{type(exc).__name__}: {cli.one_line(exc)}')
    from ulel_ident import regressor as reg
    print(f'identified {len(res["sessions"])} session(s): condition {res["condition"]:.4g}, '
          f'{res["rows"]} rows; samples from: {"; ".join(res["sources"])}; '
          f'{res["counts"].get("missing", 0)} missing')
    for i, n in enumerate(reg.BASE_NAMES):
        print(f'  {n:5s} {res["theta"][i]:12.6g} +- {res["std"][i]:.3g}')
    for j in JOINTS:
        v = res['validation'][j]
        print(f'  validation {j}: RMS error {v["rms_error"]:.4g} N m ({v["percent"]:.3g} % of '
              f'{v["rms_torque"]:.4g} N m)')
    print(f'wrote {args.out} and {res["report"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
