"""Command line: ``multinmf segment``, ``render``, ``view``, ``generate``, ``compare``, ``evaluate`` and ``batch``.

One module per subcommand (``cmd_*.py``, each with ``add_parser`` and ``run``); the pipeline
options they share are derived from :class:`multinmf.params.Params` in :mod:`.options`.

Bad input ends with one line ``multinmf: error: <file>: <problem>`` on stderr and exit code 2;
no traceback, and no output file is created. A bad command line gets one line too,
``multinmf: error: <problem> (see 'multinmf <command> --help')``, exit code 2. Ctrl-C (SIGINT) and
SIGTERM both stop the run cleanly (temporary files removed, earlier outputs untouched); the exit
code tells which: 130 for SIGINT, 143 (128 + 15) for SIGTERM.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import threading
from contextlib import contextmanager
from typing import Iterator, NoReturn, Sequence

from .. import __version__
from ..errors import MultinmfError
from . import cmd_batch, cmd_compare, cmd_evaluate, cmd_generate, cmd_render, cmd_segment, cmd_view, process

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 130, 143
COMMANDS = (cmd_segment, cmd_render, cmd_view, cmd_generate, cmd_compare, cmd_evaluate, cmd_batch)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program runs; a ``KeyboardInterrupt``, so that every clean-up
    written for Ctrl-C runs for it too."""


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` (and, through ``add_subparsers``, every subcommand's) whose errors are
    one line on stderr with exit code 2, instead of the usage message and the error."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"multinmf: error: {' '.join(message.split())} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="multinmf", description="Sparse-NMF mesh segmentation.")
    parser.add_argument("--version", action="version", version=f"multinmf {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        sub = command.add_parser(commands)
        sub.set_defaults(run=command.run, parser=sub)
    return parser


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """The parsed command line; unknown arguments are reported by their subcommand's parser."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        getattr(args, "parser", parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    return args


@contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (main thread only; the previous
    handler is restored afterwards)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminate(signum, frame) -> NoReturn:
        raise Terminated

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 bad input, 130 Ctrl-C,
    143 SIGTERM).

    Run as the program (``argv`` None: the arguments of ``sys.argv``), it makes the process's own
    settings (:func:`.process.take_over`) and freezes the objects left at the end
    (:func:`gc.freeze`), so that the interpreter's exit does not trace them all again: with NumPy,
    SciPy and scikit-learn loaded, those garbage collections took about 0.3 s.
    """
    if argv is None:
        process.take_over()
    code = _main(argv)
    if argv is None:
        gc.freeze()
    return code


def _main(argv: Sequence[str] | None) -> int:
    try:
        args = _parse(argv)
    except SystemExit as exit_:  # argparse has printed --help, --version or a one-line error
        return exit_.code if isinstance(exit_.code, int) else (EXIT_OK if exit_.code is None else EXIT_USAGE)
    try:
        with _sigterm_raises():
            return args.run(args)
    except MultinmfError as err:
        print(f"multinmf: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except Terminated:
        print("multinmf: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("multinmf: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError:
        print("multinmf: error: out of memory; lower --max-memory, --max-faces or --proxy-faces",
              file=sys.stderr)
        return EXIT_FAILED
    except Exception as err:  # a bug: one line, the traceback only on request
        if os.environ.get("MULTINMF_DEBUG"):
            raise
        print(f"multinmf: internal error: {type(err).__name__}: {err} "
              f"(please report it; set MULTINMF_DEBUG=1 to see the traceback)", file=sys.stderr)
        return EXIT_FAILED
