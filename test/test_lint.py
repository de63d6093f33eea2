"""The whole tree passes ruff with the project's short config (ruff.toml): pyflakes
(undefined names, unused imports/variables, redefinitions) and the pycodestyle errors that
are bugs. Fails with ruff's own report."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    r = subprocess.run([sys.executable, '-m', 'ruff', 'check', '--no-cache',
                        '--output-format', 'concise', str(ROOT)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_would_fail_on_an_unused_import(tmp_path):
    """The check can fail: the same config on a file with an unused import."""
    bad = tmp_path / 'bad.py'
    bad.write_text('import os\n')
    r = subprocess.run([sys.executable, '-m', 'ruff', 'check', '--no-cache', '--config',
                        str(ROOT / 'ruff.toml'), str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and 'F401' in r.stdout, r.stdout + r.stderr


# ------------------------------------------------------------------------ names

def module_aliases(files) -> dict[str, set[str]]:
    """``{alias: {the modules imported under it}}`` of every ``import m as A`` and
    ``from p import m as A`` in ``files`` whose alias is an upper-case short name or differs
    from the module's own last name (``numpy as np`` and the like included)."""
    import ast
    out: dict[str, set[str]] = {}
    for f in files:
        try:
            tree = ast.parse(Path(f).read_text(), str(f))
        except SyntaxError:
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                pairs = [(a.name, a.asname) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                pairs = [(f'{node.module}.{a.name}', a.asname) for a in node.names]
            else:
                continue
            for name, asname in pairs:
                if asname and asname != name.rsplit('.', 1)[-1]:
                    out.setdefault(asname, set()).add(name.rsplit('.', 1)[-1])
    return out


def test_one_module_alias_means_one_module_everywhere():
    """``G`` is ``graph`` wherever it is written, ``W`` is ``wire``, ``C`` is ``config``:
    a reader of any file knows what ``W.DIAGNOSTICS`` is without looking at its imports."""
    files = [f for d in ('ulel_session', 'ulel_sim', 'ulel_control', 'ulel_pso', 'test',
                         'bench', 'scripts') for f in (ROOT / d).rglob('*.py')]
    two = {a: sorted(m) for a, m in module_aliases(files).items() if len(m) > 1}
    assert not two, two


def test_the_alias_check_can_fail(tmp_path):
    (tmp_path / 'a.py').write_text('from ulel_session import wire as G\n')
    (tmp_path / 'b.py').write_text('from ulel_session import graph as G\n')
    assert module_aliases(tmp_path.glob('*.py')) == {'G': {'wire', 'graph'}}


#: a citation instead of a reason: an issue number ("issue 9", a docstring opening "10.7:"), a
#: "contract N" of a past round, or a document that is not in the tree
CITATION = r'[Ii]ssue \d+|^\s*(#|""")?\s*1\d\.\d:|contract \d|PAPER_NOTES|ARCHITECTURE'


def citations(files) -> list[str]:
    """``file:line: text`` of every line that cites instead of giving the reason."""
    import re
    pat = re.compile(CITATION)
    out = []
    for f in files:
        for i, line in enumerate(Path(f).read_text().splitlines(), 1):
            if pat.search(line):
                out.append(f'{Path(f).name}:{i}: {line.strip()}')
    return out


def test_comments_give_the_reason_not_an_issue_number():
    files = [f for d in ('ulel_session', 'ulel_sim', 'ulel_control', 'ulel_pso', 'test',
                         'bench', 'scripts') for f in (ROOT / d).rglob('*.py')
             if f.name != 'test_lint.py']
    found = citations(files)
    assert not found, '\n'.join(found)


def test_the_citation_check_can_fail(tmp_path):
    f = tmp_path / 'a.py'
    f.write_text('x = 1  # issue 9: the law\n"""11.5: 50 SIGINTs"""\ny = 2  # 11.5 periods\n')
    assert [c.split(':')[1] for c in citations([f])] == ['1', '2']


# ------------------------------------------------------------------------ markers

#: a test body that starts a session of node processes ...
SESSION_CALLS = ('_session(', 'L.session(', '_run(', 'run_session_with_kill(')
#: ... in real time (on the wall clock: the bridge is real time only)
REALTIME_WORDS = ("'--realtime'", "'--bridge'", 'realtime=True')


def unmarked_realtime_tests(files) -> list[str]:
    """``file::test`` of every test that starts a real-time session of node processes
    without the ``realtime`` marker."""
    import ast
    out = []
    for f in files:
        text = Path(f).read_text()
        for node in ast.parse(text).body:
            if not (isinstance(node, ast.FunctionDef) and node.name.startswith('test_')):
                continue
            body = ast.get_source_segment(text, node) or ''
            if not (any(c in body for c in SESSION_CALLS)
                    and any(w in body for w in REALTIME_WORDS)):
                continue
            marks = {ast.unparse(d) for d in node.decorator_list}
            if 'pytest.mark.realtime' not in marks:
                out.append(f'{Path(f).name}::{node.name}')
    return out


def test_real_time_multi_process_tests_carry_the_realtime_marker():
    """So that ``-m realtime`` selects them (and ``-m "not realtime"`` a quick run leaves
    them out); the marker is registered in conftest.py, and .ci/run selects no marker."""
    found = unmarked_realtime_tests(sorted(f for f in (ROOT / 'test').glob('test_*.py')
                                           if f.name != 'test_lint.py'))
    assert not found, found
    assert '-m' not in (ROOT / '.ci' / 'run').read_text().split()
    conftest = (ROOT / 'test' / 'conftest.py').read_text()
    assert "'markers', 'realtime:" in conftest


def test_the_marker_check_can_fail(tmp_path):
    f = tmp_path / 'test_x.py'
    f.write_text("def test_a(tmp_path):\n    _session(tmp_path, ['--realtime'])\n\n\n"
                 "@pytest.mark.realtime\ndef test_b(tmp_path):\n"
                 "    _session(tmp_path, ['--realtime'])\n")
    assert unmarked_realtime_tests([f]) == ['test_x.py::test_a']
