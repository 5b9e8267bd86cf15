"""``multinmf evaluate``: score the pipeline on the Princeton Segmentation Benchmark."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from ..errors import MultinmfError
from ..params import DEFAULTS
from .options import add_pipeline_options, flag_of, pipeline_params

K_MODES = ("protocol", "auto")


def add_parser(commands: Any) -> argparse.ArgumentParser:
    ev = commands.add_parser("evaluate", help="score a method on the Princeton benchmark")
    ev.add_argument("--psb", type=Path, required=True, help="benchmark folder (models.tsv, off/, seg/)")
    ev.add_argument("--models", help="comma-separated model ids (default all)")
    ev.add_argument("-k", default="protocol", choices=K_MODES,
                    help="protocol: one run per human segment count (default); auto: the method picks k")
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


def run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from ..evaluate import discover, evaluate_model, human_table, segmenter, summarise, write_per_model
    from ..fileio import atomic_open

    models = discover(args.psb, None if args.models is None else args.models.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    params = pipeline_params(args)
    run_model = segmenter(args.k, **{**params, "progress": False})
    rows = []
    for model in tqdm(models, desc="models", unit="model", disable=args.quiet, file=sys.stderr):
        try:
            rows.append(evaluate_model(model, run_model))
        except (MultinmfError, ValueError) as err:
            rows.append({"id": model.id, "category": model.category, "error": str(err).replace("\t", " ")})
    cache = Path(os.environ.get("MULTINMF_CACHE", Path.home() / ".cache" / "multinmf"))
    human = human_table(models, cache)
    summary = summarise(rows, human, title(args.k, params), chosen_k=args.k == "auto")
    write_per_model(args.out / "per_model.tsv", rows)
    with atomic_open(args.out / "summary.md") as handle:
        handle.write(summary)
    print(summary)
    return 0 if all("error" not in r for r in rows) else 1
