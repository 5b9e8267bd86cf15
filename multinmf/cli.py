"""Command line: ``multinmf segment``, ``generate``, ``compare`` and ``evaluate``.

Bad input ends with one line ``multinmf: error: <file>: <problem>`` on stderr and exit code 2;
no traceback, and no output file is created.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from . import __version__
from .errors import MultinmfError, ParameterError
from .batch import add_batch_parser, add_scheduler_arguments, run_batch
from .evaluate import add_evaluate_parser, run_evaluate

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def _k_list(text: str) -> list[int | str]:
    if text == "auto":
        return ["auto"]
    try:
        values = [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"-k takes integers such as 5 or 4,6,8, or auto; got {text!r}") from None
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"-k values must be at least 1, got {text!r}")
    return values


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a non-negative finite number, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _non_negative(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="multinmf", description="Sparse-NMF mesh segmentation.")
    parser.add_argument("--version", action="version", version=f"multinmf {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    seg = commands.add_parser("segment", help="segment a mesh into k parts")
    seg.add_argument("input", type=Path, help="mesh file (OFF, PLY, OBJ, STL, GLB)")
    seg.add_argument("-k", "--n-segments", dest="k", type=_k_list, required=True,
                     help="number of segments, or a list such as 4,6,8 (one output set per k)")
    seg.add_argument("-o", "--output", type=Path, required=True, help="coloured PLY to write")
    seg.add_argument("--seg", type=Path, help="write labels, one per input face (.seg)")
    seg.add_argument("--json", help="write a JSON summary ('-' for stdout)")
    seg.add_argument("--memberships", type=Path, help="write soft memberships (k x faces float32 .npy)")
    seg.add_argument("--split-dir", type=Path, help="write one mesh per segment into this directory")
    seg.add_argument("--method", default="nmf", choices=["nmf", "spectral"],
                     help="sparse NMF, or the spectral-clustering baseline")
    seg.add_argument("--resolution", default="multires", choices=["multires", "full"],
                     help="decimated proxy + refinement (default), or the dense method on every face")
    seg.add_argument("--solver", default="hals", choices=["hals", "anls"])
    seg.add_argument("--affinity", default="adaptive", choices=["adaptive", "gaussian", "local", "reciprocal"],
                     help="adaptive (default): Gaussians with one width and with a width per face, keeping "
                          "the segmentation that cuts along concave creases; or one of them; or the paper's "
                          "reciprocal")
    seg.add_argument("--sigma", type=_positive, help="Gaussian width (default half the mean distance)")
    seg.add_argument("--delta", type=_non_negative, default=0.03, help="geodesic weight (default 0.03)")
    seg.add_argument("--eta", type=_non_negative, default=0.15, help="convex-edge angular weight (0.15)")
    seg.add_argument("--angular", default="angle", choices=["angle", "cosine"],
                     help="angular distance term: the dihedral angle (default), or the paper's 1 - cos")
    seg.add_argument("--area-weighted", action="store_true",
                     help="weight the affinity by face areas (for uneven triangulations)")
    seg.add_argument("--sparsity", type=_non_negative, help="L1 penalty λ on memberships")
    seg.add_argument("--mu", type=_non_negative, help="Frobenius penalty μ on the basis")
    seg.add_argument("--proxy-faces", type=_positive_int, default=3000,
                     help="faces of the decimated proxy (multires, default 3000)")
    seg.add_argument("--no-refine", dest="refine", action="store_false",
                     help="multires: keep the projected labels (no patch NMF, no graph cut)")
    seg.add_argument("--patch-nmf", action="store_true",
                     help="multires: re-estimate band memberships by patch-local NMF before the graph cut")
    seg.add_argument("--smoothing", type=_non_negative, default=1.0,
                     help="graph-cut boundary smoothness λ (default 1.0)")
    seg.add_argument("--patch-faces", type=_positive_int, default=600,
                     help="largest patch problem of the refinement (default 600)")
    seg.add_argument("--init", default="nndsvd", choices=["nndsvd", "random", "kmeans"],
                     help="NMF starting point (default nndsvd)")
    seg.add_argument("--n-init", type=_positive_int, default=1,
                     help="NMF runs, keeping the lowest objective (default 1)")
    seg.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    seg.add_argument("--threads", type=_positive_int, help="cap BLAS threads")
    seg.add_argument("--max-memory", default="4GiB", help="memory budget (default 4GiB)")
    seg.add_argument("--max-faces", type=_positive_int,
                     help="refuse meshes with more faces, checked from the file header before the mesh "
                          "is read (default: --max-memory / 800 bytes, the peak memory per face measured "
                          "for load, decimation, dual graph and k-d tree; about 5.4 million faces at 4GiB)")
    add_scheduler_arguments(seg, "multires: solve the refinement's patches on this Dask scheduler "
                                 "(e.g. tcp://host:8786; same labels as the local run)")
    seg.add_argument("--quiet", action="store_true", help="no progress or messages on stderr")

    gen = commands.add_parser("generate", help="write a synthetic mesh with its ground-truth parts")
    gen.add_argument("shape", choices=["starfish", "table", "hand"])
    gen.add_argument("--faces", type=_positive_int, default=3000, help="face count (default 3000)")
    gen.add_argument("-o", "--output", type=Path, required=True, help="mesh to write (.off)")
    gen.add_argument("--seg", type=Path, help="write the true part of every face (.seg)")

    cmp_ = commands.add_parser("compare", help="benchmark metrics of two segmentations of a mesh")
    cmp_.add_argument("mesh", type=Path)
    cmp_.add_argument("seg_a", type=Path, help="evaluated segmentation (.seg)")
    cmp_.add_argument("seg_b", type=Path, help="reference segmentation (.seg)")
    cmp_.add_argument("--json", help="also write the metrics as JSON ('-' for stdout only)")

    add_evaluate_parser(commands)
    add_batch_parser(commands)
    return parser


def _outputs_for_k(args: argparse.Namespace, k: int, several: bool) -> dict[str, Path | str | None]:
    def with_k(path: Path | None) -> Path | None:
        if path is None or not several:
            return path
        return path.with_name(f"{path.stem}_k{k}{path.suffix}")

    json_path = args.json if args.json in (None, "-") else with_k(Path(args.json))
    split_dir = None if args.split_dir is None else (args.split_dir / f"k{k}" if several else args.split_dir)
    return {"ply": with_k(args.output), "seg": with_k(args.seg), "json": json_path,
            "memberships": with_k(args.memberships), "split_dir": split_dir}


def _check_output_paths(args: argparse.Namespace, outputs: list[dict]) -> None:
    source = args.input.resolve()
    for out in outputs:
        for key, path in out.items():
            if path is None or path == "-" or key == "split_dir":
                continue
            path = Path(path)
            if path.resolve() == source:
                raise ParameterError(f"{path}: output would overwrite the input mesh")
            parent = path.parent if str(path.parent) else Path(".")
            if not parent.is_dir():
                raise ParameterError(f"{path}: output directory {parent} does not exist")


def run_segment(args: argparse.Namespace) -> int:
    from threadpoolctl import threadpool_limits

    from . import io
    from .affinity import check_memory, parse_bytes
    from .batch import ClusterMap, cluster_security, connect_scheduler
    from .mesh import declared_face_count, default_max_faces, load_mesh
    from .segment import Params, segment_many

    ks = args.k
    outputs = [_outputs_for_k(args, k, len(ks) > 1) for k in ks]
    io.check_output_paths([path for out in outputs for key, path in out.items()
                           if path not in (None, "-") and key != "split_dir"], args.input)
    _check_output_paths(args, outputs)
    for out in outputs:
        if out["split_dir"] is not None:
            io.check_output_directory(out["split_dir"])
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    params = dict(method=args.method, resolution=args.resolution, solver=args.solver,
                  affinity=args.affinity, sigma=args.sigma, delta=args.delta, eta=args.eta,
                  angular=args.angular, area_weighted=args.area_weighted,
                  sparsity=args.sparsity, mu=args.mu, init=args.init, n_init=args.n_init,
                  proxy_faces=args.proxy_faces,
                  refine=args.refine, patch_nmf=args.patch_nmf, smoothing=args.smoothing, patch_faces=args.patch_faces,
                  seed=args.seed, max_memory=args.max_memory, progress=not args.quiet)
    client = None
    try:
        Params(**params)  # refuse bad parameters before reading the mesh
        security = cluster_security(args)
        if args.scheduler is not None and args.resolution == "full":
            raise ParameterError("--scheduler runs the multires refinement's patches; "
                                 "--resolution full has none")
        max_faces = args.max_faces or default_max_faces(parse_bytes(args.max_memory))
        if args.resolution == "full":  # the dense matrix is the binding limit: refuse from the header
            declared = declared_face_count(args.input)
            if declared is not None:
                check_memory(declared, args.max_memory, copies=2 if args.affinity == "adaptive" else 1)
        start = time.perf_counter()
        mesh = load_mesh(args.input, max_faces=max_faces)
        load_seconds = time.perf_counter() - start
        log(f"{args.input}: {mesh.n_source_faces} faces ({mesh.n_faces} triangles)")
        map_patches = map
        if args.scheduler is not None:
            client = connect_scheduler(args.scheduler, security, log)
            map_patches = ClusterMap(client)
        with threadpool_limits(limits=args.threads):
            results = segment_many(mesh, None, ks, map_patches=map_patches, **params)
    except MultinmfError as err:  # every message names the input file
        if str(args.input) in str(err) or (args.scheduler and str(err).startswith(args.scheduler)):
            raise
        raise type(err)(f"{args.input}: {err}") from None
    finally:
        if client is not None:
            client.close()
    run_info = {"input": str(args.input), "input_sha256": _sha256(args.input),
                "threads": args.threads, "max_faces": max_faces}
    with io.staged_outputs():  # every output file appears, or none does
        for result, out in zip(results, outputs):
            write_start = time.perf_counter()
            io.write_labelled_ply(out["ply"], mesh, result.labels)
            if out["seg"] is not None:
                io.write_seg(out["seg"], result.labels)
            if out["memberships"] is not None:
                io.write_memberships(out["memberships"], result.memberships)
            if out["split_dir"] is not None:
                io.write_segment_meshes(out["split_dir"], mesh, result.labels, args.output.stem)
            summary = result.summary()
            summary.update(run_info)
            summary["outputs"] = {key: str(path) for key, path in out.items() if path is not None}
            summary["timings"] = {"load": round(load_seconds, 4), **summary["timings"],
                                  "write": round(time.perf_counter() - write_start, 4)}
            if out["json"] is not None:
                io.write_json(out["json"], summary)
            log(f"k={result.n_segments}: {result.n_regions} regions -> {out['ply']}")
    log(f"done in {time.perf_counter() - start:.2f} s")
    return EXIT_OK


def _sha256(path: Path) -> str:
    """Hex SHA-256 of a file, recorded in the JSON summary so a result can be matched to its input."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def run_generate(args: argparse.Namespace) -> int:
    from . import datasets, io

    shape = datasets.make(args.shape, n_faces=args.faces)
    io.write_off(args.output, shape.vertices, shape.faces)
    if args.seg is not None:
        io.write_seg(args.seg, shape.labels)
    print(f"{args.output}: {args.shape} with {len(shape.faces)} faces, {shape.n_parts} parts", file=sys.stderr)
    return EXIT_OK


def run_compare(args: argparse.Namespace) -> int:
    from . import io
    from .mesh import load_mesh
    from .metrics import compare

    mesh = load_mesh(args.mesh)
    labels_a, labels_b = io.read_seg(args.seg_a), io.read_seg(args.seg_b)
    for path, labels in ((args.seg_a, labels_a), (args.seg_b, labels_b)):
        if len(labels) != mesh.n_source_faces:
            raise MultinmfError(f"{path}: {len(labels)} labels for {mesh.n_source_faces} faces of {args.mesh}")
    if mesh.n_source_faces != mesh.n_faces:
        labels_a, labels_b = labels_a[mesh.face_origin], labels_b[mesh.face_origin]
    scores = compare(mesh.vertices, mesh.faces, labels_a, labels_b)
    if args.json != "-":
        for name, value in scores.items():
            print(f"{name:10s} {'undefined' if value is None else f'{value:.6f}'}")
    if args.json is not None:
        io.write_json(args.json, scores)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 bad input, 130 Ctrl-C)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed its usage message
        return exit_.code if isinstance(exit_.code, int) else (EXIT_OK if exit_.code is None else EXIT_USAGE)
    runner = {"segment": run_segment, "generate": run_generate, "compare": run_compare,
              "evaluate": run_evaluate, "batch": run_batch}[args.command]
    try:
        return runner(args)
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
        import os

        if os.environ.get("MULTINMF_DEBUG"):
            raise
        print(f"multinmf: internal error: {type(err).__name__}: {err} "
              f"(please report it; set MULTINMF_DEBUG=1 to see the traceback)", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
