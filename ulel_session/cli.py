"""What the command-line tools share: one-line errors, input and output paths, progress.

``ulel-batch``, ``ulel-analyze``, ``ulel-report`` and ``python -m ulel_session.compare``
read a session given as a session folder (``DIR`` holding ``bag/`` and maybe
``summary.json``), a bag folder or a ``.mcap`` file (:func:`find_bag`), check every output
path before any work starts (:func:`check_out_file`, :func:`check_out_dir`,
:func:`check_new_bag`), and end a bad argument with one line naming it and why, exit code 2,
no traceback (:class:`Parser`, :class:`CliError`). :class:`OutDir` removes an output folder
it created when the command fails, so no empty or half-written ``--out`` is left behind.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

#: Exit code of a bad argument / input (argparse's own).
EXIT_USAGE = 2


class CliError(Exception):
    """A bad argument or input: its text is one line for stderr (``prog: error: TEXT``)."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block) and exit code 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f'{self.prog}: error: {message}\n')


def one_line(exc: BaseException) -> str:
    """The text of an exception on one line (its type name if it has none)."""
    return ' '.join(str(exc).split()) or type(exc).__name__


def fail(prog: str, msg) -> int:
    """Print ``prog: error: msg`` (one line) to stderr; returns :data:`EXIT_USAGE`."""
    text = one_line(msg) if isinstance(msg, BaseException) else ' '.join(str(msg).split())
    print(f'{prog}: error: {text}', file=sys.stderr)
    return EXIT_USAGE


# ------------------------------------------------------------------------ inputs

def is_bag_dir(p: Path) -> bool:
    """A rosbag2 folder: a ``metadata.yaml`` or at least one ``.mcap`` file in it."""
    return (p / 'metadata.yaml').is_file() or any(p.glob('*.mcap'))


def find_bag(path, arg: str = 'INPUT') -> Path:
    """The bag of a session given as a session folder, a bag folder, metadata.yaml or .mcap.

    Raises
    ------
    CliError
        No such path, not a bag, or a folder holding several bags.
    """
    p = Path(path)
    if not p.exists():
        raise CliError(f'{arg} {p}: no such file or directory')
    if p.is_file():
        if p.suffix == '.mcap' or p.name == 'metadata.yaml':
            return p
        raise CliError(f'{arg} {p}: not a bag (expected a session folder, a bag folder or '
                       'a .mcap file)')
    if is_bag_dir(p):
        return p
    subs = sorted(d for d in p.iterdir() if d.is_dir() and is_bag_dir(d))
    if len(subs) == 1:
        return subs[0]
    if not subs:
        raise CliError(f'{arg} {p}: not a bag (no metadata.yaml or .mcap file in it or in a '
                       'subfolder)')
    raise CliError(f'{arg} {p}: several bags in it ({", ".join(d.name for d in subs)}); '
                   'give one')


def session_dir_of(bag: Path) -> Path:
    """The session folder of a bag path (the folder holding ``bag/``, or the bag folder)."""
    b = Path(bag)
    d = b.parent if b.is_file() else b
    return d.parent if (d.parent / 'summary.json').is_file() or d.name == 'bag' else d


def check_in_text(arg: str, path) -> Path:
    """An input text file (YAML/JSON) that exists, is a file and is UTF-8 text."""
    p = Path(path)
    if not p.exists():
        raise CliError(f'{arg} {p}: no such file')
    if not p.is_file():
        raise CliError(f'{arg} {p}: is a directory, expected a file')
    try:
        with open(p, 'rb') as fh:
            head = fh.read(1 << 16)
    except OSError as exc:
        raise CliError(f'{arg} {p}: cannot read ({exc.strerror})') from None
    if head.startswith(b'\x89MCAP') or b'\x00' in head:
        raise CliError(f'{arg} {p}: a binary file (a bag?), expected a YAML parameter file')
    try:
        head.decode('utf-8')
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:     # not just a character cut at the block's end
            raise CliError(f'{arg} {p}: not UTF-8 text') from None
    return p


# ------------------------------------------------------------------------ outputs

def _first_existing(p: Path) -> Path:
    a = p.absolute()
    while not a.exists():
        a = a.parent
    return a


def _check_creatable(arg: str, p: Path, what: str) -> None:
    """The missing part of ``p`` can be made: its nearest existing ancestor is a writable
    folder."""
    base = _first_existing(p.parent)
    if not base.is_dir():
        raise CliError(f'{arg} {p}: cannot create {what}: {base} is a file, not a folder')
    if not os.access(base, os.W_OK | os.X_OK):
        raise CliError(f'{arg} {p}: cannot create {what}: {base} is not writable')


def check_out_file(arg: str, path, suffix: str | None = None) -> Path:
    """An output file path that can be written: not a folder, its folder makeable.

    ``suffix`` (e.g. ``'.json'``) is required when given.
    """
    p = Path(path)
    if str(path).endswith(os.sep) or p.is_dir():
        raise CliError(f'{arg} {p}: is a directory, expected a file name'
                       + (f' (e.g. {p / ("out" + suffix)})' if suffix else ''))
    if suffix and p.suffix != suffix:
        raise CliError(f'{arg} {p}: expected a {suffix} file name')
    if p.exists() and not os.access(p, os.W_OK):
        raise CliError(f'{arg} {p}: not writable')
    _check_creatable(arg, p, 'the file')
    return p


def check_out_dir(arg: str, path) -> Path:
    """An output folder that exists as a folder or can be made."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f'{arg} {p}: is a file, expected a folder')
    if p.exists() and not os.access(p, os.W_OK | os.X_OK):
        raise CliError(f'{arg} {p}: not writable')
    _check_creatable(arg, p, 'the folder')
    return p


def check_new_bag(arg: str, path) -> Path:
    """A bag folder to write: a new path or an empty folder (a bag is never overwritten)."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise CliError(f'{arg} {p}: is a file; a bag is written as a new folder')
        if any(p.iterdir()):
            raise CliError(f'{arg} {p}: exists and is not empty (a bag is never overwritten; '
                           'remove it or give a new folder)')
    _check_creatable(arg, p, 'the bag folder')
    return p


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file beside it (never half-written)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f'.{p.name}.tmp{os.getpid()}')
    try:
        tmp.write_text(text)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p


class OutDir:
    """Context manager around the work that fills an output folder.

    The folder (and missing parents) is created on entry; if the body raises, every folder
    this created is removed again (with what was written into it), so a failed command
    leaves no empty or half-written ``--out`` behind. A folder that existed before is kept.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.created: list[Path] = []

    def __enter__(self) -> Path:
        missing = []
        a = self.path.absolute()
        while not a.exists():
            missing.append(a)
            a = a.parent
        self.path.mkdir(parents=True, exist_ok=True)
        self.created = missing          # deepest first
        return self.path

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None and self.created:
            shutil.rmtree(self.created[-1], ignore_errors=True)
        return False


# ------------------------------------------------------------------------ progress

class Progress:
    """Progress of ``total`` units on stderr: ``prog: done/total units, E s, ~R s left``.

    The estimate comes from the units finished so far and is shown only once ``workers``
    units are done (before that the first units of a parallel pool all finish together and
    any estimate is off by the pool width). At most one line per ``every`` seconds.
    """

    def __init__(self, prog: str, total: int, unit: str = 'runs', workers: int = 1,
                 every: float = 2.0, stream=None):
        self.prog, self.total, self.unit = prog, int(total), unit
        self.workers = max(1, int(workers))
        self.every = every
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.monotonic()
        self.last = -1e9
        self.done = 0

    def estimate(self, done: int, elapsed: float):
        """Seconds left, or ``None`` while fewer than ``workers`` units are done."""
        if done < min(self.workers, self.total) or done <= 0:
            return None
        return elapsed / done * (self.total - done)

    def line(self, done: int, elapsed: float) -> str:
        est = self.estimate(done, elapsed)
        tail = '' if est is None else f', ~{est:.0f} s left'
        return f'{self.prog}: {done}/{self.total} {self.unit} done, {elapsed:.0f} s{tail}'

    def step(self, n: int = 1, force: bool = False) -> None:
        self.done += n
        now = time.monotonic()
        if force or self.done >= self.total or now - self.last >= self.every:
            self.last = now
            print(self.line(self.done, now - self.t0), file=self.stream, flush=True)
