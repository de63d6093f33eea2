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
