"""Command-line options shared by the subcommands, derived from the parameter declarations.

:func:`add_pipeline_options` gives a subcommand one flag per field of
:class:`multinmf.params.Params` (``--seed`` for ``random_state``; ``--quiet`` for ``progress``),
with the declared default, constraint and help text, so ``segment``, ``batch`` and ``evaluate``
accept the same pipeline options.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable

from ..cluster import CONNECT_TIMEOUT
from ..errors import ParameterError
from ..factorize import AUTO_K
from ..params import DEFAULTS, Spec, specs
from ..validation import check_integer, check_positive

#: ``Params`` fields that have no flag of their own (``progress`` is ``--quiet``).
_NO_FLAG = ("progress",)


def flag_of(name: str) -> str:
    """The command-line flag of the pipeline parameter ``name``."""
    spec = specs()[name]
    if spec.flag is not None:
        return spec.flag
    if DEFAULTS[name] is True:
        return f"--no-{name.replace('_', '-')}"
    return f"--{name.replace('_', '-')}"


def _argument_type(spec: Spec) -> Callable[[str], Any]:
    """argparse ``type=``: the text as the declared type (its range is checked by
    :func:`pipeline_params`, so that the message can name the input file)."""
    def convert(text: str) -> Any:
        try:
            return spec.parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {spec.doc_type.split(',')[0]}, got {text!r}") from None

    return convert


def add_pipeline_options(parser: argparse.ArgumentParser) -> None:
    """One flag per pipeline parameter, plus ``--quiet``."""
    group = parser.add_argument_group("pipeline options (as NMFSegmenter's parameters)")
    for name, spec in specs().items():
        if name in _NO_FLAG:
            continue
        default = DEFAULTS[name]
        if isinstance(default, bool):
            group.add_argument(flag_of(name), dest=name, action="store_false" if default else "store_true",
                               help=spec.help)
        elif spec.choices is not None:
            group.add_argument(flag_of(name), dest=name, default=default, choices=spec.choices,
                               help=f"{spec.help} (default {default})")
        else:
            group.add_argument(flag_of(name), dest=name, default=default, type=_argument_type(spec),
                               metavar=flag_of(name).lstrip("-").upper().replace("-", "_"),
                               help=spec.help if default is None else f"{spec.help} (default {default})")
    parser.add_argument("--quiet", action="store_true", help="no progress or messages on stderr")


def pipeline_params(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`multinmf.params.Params` keywords of a parsed command line, each checked by its
    declared constraint.

    Raises
    ------
    ParameterError
        Naming the flag, e.g. ``--delta must lie in [0, 1], got 2.0``.
    """
    params = {name: spec.check(flag_of(name), getattr(args, name))
              for name, spec in specs().items() if name not in _NO_FLAG}
    params["progress"] = not args.quiet
    return params


def k_values(text: str) -> list[int | str]:
    """``-k``: ``5``, a list ``4,6,8``, a range ``2..12`` (both ends in), a mix ``2..4,6``, or ``auto``."""
    if text == AUTO_K:
        return [AUTO_K]
    try:
        values = [v for part in text.split(",") for v in _k_part(part)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"-k takes integers such as 5, 4,6,8 or 2..12, or auto; got {text!r}") from None
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"-k values must be at least 1, got {text!r}")
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"-k values must differ, got {text!r}")
    return values


def _k_part(part: str) -> list[int]:
    """``5`` -> [5]; ``2..4`` -> [2, 3, 4] (a range must run upwards)."""
    if ".." not in part:
        return [int(part)]
    low, high = (int(end) for end in part.split(".."))
    if high < low:
        raise ValueError(part)
    return list(range(low, high + 1))


def positive_int(text: str) -> int:
    """argparse ``type=`` for counts: an integer >= 1."""
    try:
        return check_integer("value", int(text), 1)
    except (ValueError, ParameterError):
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None


def positive_seconds(text: str) -> float:
    """argparse ``type=`` for durations: a finite number of seconds > 0."""
    try:
        return check_positive("value", float(text))
    except (ValueError, ParameterError):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}") from None


def add_up_option(parser: argparse.ArgumentParser) -> None:
    """``--up x|y|z`` (and ``-x``, ``-y``, ``-z``): the axis a picture draws upwards."""
    up = parser.add_mutually_exclusive_group()
    up.add_argument("--up", choices=("x", "y", "z"), help="axis drawn upwards in pictures (default: guessed)")
    for axis in "xyz":
        up.add_argument(f"-{axis}", dest="up", action="store_const", const=axis, help=f"same as --up {axis}")


def check_picture_path(path: Path) -> None:
    """Refuse, before any work, a picture whose name does not end in ``.png``."""
    from ..fileio import check_suffix
    from ..render import PNG_SUFFIXES

    check_suffix(path, PNG_SUFFIXES, "a picture (.png)")


def check_page_path(path: Path) -> None:
    """Refuse, before any work, a page whose name does not end in ``.html`` or ``.htm``."""
    from ..fileio import check_suffix
    from ..viewer import HTML_SUFFIXES

    check_suffix(path, HTML_SUFFIXES, "a page (.html)")


def add_scheduler_arguments(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--scheduler``, ``--connect-timeout`` and the TLS options (``batch`` and ``segment``)."""
    parser.add_argument("--scheduler", metavar="ADDRESS", help=help_text)
    parser.add_argument("--connect-timeout", type=positive_seconds, default=CONNECT_TIMEOUT, metavar="SECONDS",
                        help="give up when --scheduler does not answer within this time "
                             f"(default {CONNECT_TIMEOUT:g})")
    parser.add_argument("--tls-ca-file", type=Path, metavar="FILE", help="CA certificate (PEM) for --scheduler")
    parser.add_argument("--tls-cert", type=Path, metavar="FILE", help="client certificate (PEM)")
    parser.add_argument("--tls-key", type=Path, metavar="FILE",
                        help="client private key (PEM; not needed if --tls-cert holds it)")


def cluster_security(args: argparse.Namespace):
    """Dask ``Security`` from the TLS options of a parsed command line, or None without them."""
    tls = {"--tls-ca-file": args.tls_ca_file, "--tls-cert": args.tls_cert, "--tls-key": args.tls_key}
    given = {name: path for name, path in tls.items() if path is not None}
    if not given:
        return None
    if args.scheduler is None:
        raise ParameterError(f"{', '.join(given)}: TLS options need --scheduler (the local cluster is loopback only)")
    if not args.scheduler.startswith("tls://"):
        raise ParameterError(f"{args.scheduler}: TLS options need a tls:// scheduler address")
    for name in ("--tls-ca-file", "--tls-cert"):
        if tls[name] is None:
            raise ParameterError(f"{name} is required with TLS (CA, client certificate, optional key)")
    for name, path in given.items():
        if not path.is_file():
            raise ParameterError(f"{path}: {name} file not found")
    from distributed.security import Security

    return Security(tls_ca_file=str(args.tls_ca_file), tls_client_cert=str(args.tls_cert),
                    tls_client_key=None if args.tls_key is None else str(args.tls_key),
                    require_encryption=True)
