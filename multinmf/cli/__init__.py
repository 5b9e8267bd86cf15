"""Command line: ``multinmf segment``, ``generate``, ``compare``, ``evaluate`` and ``batch``.

One module per subcommand (``cmd_*.py``, each with ``add_parser`` and ``run``); the pipeline
options they share are derived from :class:`multinmf.params.Params` in :mod:`.options`.

Bad input ends with one line ``multinmf: error: <file>: <problem>`` on stderr and exit code 2;
no traceback, and no output file is created.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

from .. import __version__
from ..errors import MultinmfError
from . import cmd_batch, cmd_compare, cmd_evaluate, cmd_generate, cmd_segment

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
COMMANDS = (cmd_segment, cmd_generate, cmd_compare, cmd_evaluate, cmd_batch)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="multinmf", description="Sparse-NMF mesh segmentation.")
    parser.add_argument("--version", action="version", version=f"multinmf {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(commands).set_defaults(run=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 bad input, 130 Ctrl-C)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed its usage message
        return exit_.code if isinstance(exit_.code, int) else (EXIT_OK if exit_.code is None else EXIT_USAGE)
    try:
        return args.run(args)
    except MultinmfError as err:
        print(f"multinmf: error: {err}", file=sys.stderr)
        return EXIT_USAGE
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
