"""``multinmf evaluate``: score the pipeline on the Princeton Segmentation Benchmark."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..errors import ParameterError
from ..evaluate import K_MODES
from ..params import DEFAULTS
from .options import add_pipeline_options, flag_of, pipeline_params


def add_parser(commands: Any) -> argparse.ArgumentParser:
    ev = commands.add_parser("evaluate", help="score a method on the Princeton benchmark")
    ev.add_argument("--psb", type=Path, required=True, help="benchmark folder (models.tsv, off/, seg/)")
    ev.add_argument("--models", help="comma-separated model ids (default all)")
    ev.add_argument("-k", default="protocol", choices=K_MODES,
                    help="protocol: one run per human segment count (default); mode: one run at the most common "
                         "human count; auto: the method picks k")
    ev.add_argument("--hierarchical", action="store_true",
                    help="nest the runs of each model (segment --hierarchical)")
    ev.add_argument("--out", type=Path, default=Path("out/evaluate"), help="results folder")
    add_pipeline_options(ev)
    return ev


def title(k_mode: str, params: dict[str, Any]) -> str:
    """The summary's title: the main choices, then every other option that differs from its default."""
    main = (f"{params['method']}, {params['resolution']}, {params['affinity']} affinity, {params['angular']} "
            f"angular term, k = {k_mode}, seed {params['random_state']}")
    shown = {"method", "resolution", "affinity", "angular", "random_state", "progress"}
    others = [f"{flag_of(name)}" if isinstance(value, bool) else f"{flag_of(name)} {value}"
              for name, value in params.items() if name not in shown and value != DEFAULTS[name]]
    return ", ".join([main, *others])


def _prepare_out(out: Path, tables: list[Path]) -> None:
    """Create the results folder and check that its ``tables`` can be written, or refuse in one
    line (exit 2) before any model is run."""
    from ..fileio import check_output_paths

    if out.exists() and not out.is_dir():
        raise ParameterError(f"{out}: --out exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ParameterError(f"{out}: cannot create the results folder ({err.strerror or err})") from None
    check_output_paths(tables)


def run(args: argparse.Namespace) -> int:
    """Run ``multinmf evaluate``: 0 when every model was scored, 1 when any failed (the tables
    are written in both cases, the failed models listed with their error)."""
    from ..progress import bar
    from ..evaluate import discover, evaluate_models, segmenter, summarise, write_per_model
    from ..fileio import atomic_open

    models = discover(args.psb, None if args.models is None else args.models.split(","))
    params = pipeline_params(args)
    per_model, summary_md = args.out / "per_model.tsv", args.out / "summary.md"
    _prepare_out(args.out, [per_model, summary_md])
    run_model = segmenter(args.k, args.hierarchical, **params)  # its bars (distances, NMF k=…) show the model's progress per k
    cache = Path(os.environ.get("MULTINMF_CACHE", Path.home() / ".cache" / "multinmf"))
    rows, human = evaluate_models(bar(models, desc="models", enabled=not args.quiet, unit="model", leave=True),
                                  run_model, cache, args.k)
    name = f"{args.k}, hierarchical" if args.hierarchical else args.k
    summary = summarise(rows, human, title(name, params), chosen_k=args.k == "auto")
    write_per_model(per_model, rows)
    with atomic_open(summary_md) as handle:
        handle.write(summary)
    print(summary)
    return 0 if all("error" not in r for r in rows) else 1
