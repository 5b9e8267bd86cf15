"""Experiment 4: NMF solvers on the same matrices — time to a given objective, final objective,
labels.

For every model (default: the first models of the first four categories): the proxy's Markov
matrix S = diag(row_scale) A (``common.prepare``, as in ``nmf_vs_spectral.py``), k = the most frequent human segment
count, the default (λ, μ) of ``default_regularization`` and one common start (the package's
NNDSVD initialisation, ``sparse_nmf(..., max_iter=0)``). Solvers:

* ``hals``, ``anls`` — ``multinmf.nmf.sparse_nmf`` (SNMF/R: ½‖S − WH‖² + μ/2‖W‖² + λ/2 Σ_j ‖h_j‖₁²);
* ``sk-cd``, ``sk-mu`` — scikit-learn ``NMF`` (solver ``cd`` / ``mu``, Frobenius loss) fitted on
  the explicit S with ``init="custom"``, ``alpha_W=0``, ``l1_ratio=1`` and ``alpha_H = λ / n``: its
  penalty is ``n·alpha_H·‖H‖₁ = λ Σ_j ‖h_j‖₁`` — linear, not squared, in each column's L1 norm (the
  two have the same gradient where columns of H sum to 1, the default gauge) — and nothing
  penalises W, so its factors drift in the gauge (W a, H / a).

Every result is scored with the same yardstick, ``multinmf.nmf.objective`` (λ, μ as above), both
raw and after the best rescaling (W a, H / a) (closed form; it changes neither the fit nor the
labels, and removes the sklearn gauge drift). Each solver is run from the common start with a
geometric schedule of iteration budgets (tol = 0), each run timed from scratch (CPU seconds),
so the "time to reach" a target is an exact measurement at the schedule's resolution (×1.5). The
target is within 1 % (``--within``) of the best final balanced objective among the solvers. A
second run per solver uses its own default stopping rule (the defaults ``max_iter`` and ``tol``
of ``sparse_nmf`` and of scikit-learn's ``NMF``). Labels are the argmax of H on the proxy (no post-processing);
agreement is the Rand index (1 = identical) with ``hals``.

Usage::

    python experiments/solvers.py [--models 1,21,41,61] [--max-iter 200] [--within 0.01] [--jobs 2]
"""

from __future__ import annotations

import inspect
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (Model, base_parser, fmt, header, limit_threads, log, mean_of, prepare,  # noqa: E402
                    rand_agreement, run_parallel, select_models, write_markdown)

from multinmf.nmf import default_regularization, objective, sparse_nmf  # noqa: E402

SOLVERS = ("hals", "anls", "sk-cd", "sk-mu")


def default_stop(function: Callable) -> tuple[int, float]:
    """``(max_iter, tol)`` defaults of a solver function or class."""
    parameters = inspect.signature(function).parameters
    return parameters["max_iter"].default, parameters["tol"].default


def _sklearn_nmf():
    from sklearn.decomposition import NMF

    return NMF


#: Each solver's own stopping rule: multinmf's ``sparse_nmf`` and scikit-learn's ``NMF`` defaults.
DEFAULT_STOP = {"hals": default_stop(sparse_nmf), "anls": default_stop(sparse_nmf),
                "sk-cd": default_stop(_sklearn_nmf()), "sk-mu": default_stop(_sklearn_nmf())}


def schedule(max_iter: int, ratio: float = 1.5) -> list[int]:
    points, x = [], 1.0
    while x < max_iter:
        points.append(int(round(x)))
        x = max(x * ratio, x + 1)
    return sorted(set(points + [max_iter]))


def make_solvers(A, rs, S, k, lam, mu, W0, H0) -> dict[str, Callable[[int, float], tuple]]:
    from sklearn.decomposition import NMF

    def ours(solver):
        def run(max_iter, tol):
            r = sparse_nmf(A, k, row_scale=rs, symmetric=True, sparsity=lam, mu=mu, solver=solver,
                           init=(W0, H0), max_iter=max_iter, tol=tol)
            return r.W, r.H, r.n_iter
        return run

    def sklearn(solver):
        def run(max_iter, tol):
            model = NMF(n_components=k, init="custom", solver=solver, beta_loss="frobenius", tol=tol,
                        max_iter=max_iter, alpha_W=0.0, alpha_H=lam / S.shape[0], l1_ratio=1.0,
                        shuffle=False, random_state=0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # ConvergenceWarning at the iteration budget
                W = model.fit_transform(S, W=W0.copy(), H=H0.copy())
            return W, model.components_, model.n_iter_
        return run

    return {"hals": ours("hals"), "anls": ours("anls"), "sk-cd": sklearn("cd"), "sk-mu": sklearn("mu")}


def balanced(W: np.ndarray, H: np.ndarray, lam: float, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """(W a, H / a) with a minimising μ/2 a²‖W‖² + λ/(2a²) Σ_j ‖h_j‖₁²."""
    w2 = float(np.sum(W * W))
    l1 = float(np.sum(H.sum(axis=0) ** 2))
    if w2 <= 0 or l1 <= 0 or lam <= 0 or mu <= 0:
        return W, H
    a = (lam * l1 / (mu * w2)) ** 0.25
    return W * a, H / a


def run_model(item: tuple[Model, int, int]) -> dict[str, Any]:
    model, max_iter, proxy_faces = item
    prep = prepare(model, proxy_faces)
    A, rs = prep.problem.affinity, prep.problem.row_scale
    n = A.shape[0]
    k = prep.mode_k
    S = rs[:, None] * A.astype(np.float64)
    lam, mu = default_regularization(n, n, k, mean_row_sum=float(S.sum(axis=1).mean()))
    start = time.process_time()
    init = sparse_nmf(A, k, row_scale=rs, symmetric=True, max_iter=0, init="nndsvd")
    init_seconds = time.process_time() - start
    W0, H0 = init.W, init.H
    solvers = make_solvers(A, rs, S, k, lam, mu, W0, H0)

    def f(W, H):
        return objective(A, W, H, row_scale=rs, sparsity=lam, mu=mu, symmetric=True)

    out: dict[str, Any] = {"id": model.id, "category": model.category, "n": n, "k": k, "lam": lam,
                           "mu": mu, "init_seconds": init_seconds, "f_init": f(W0, H0),
                           "trace": {}, "default": {}, "labels": {}}
    for name, run in solvers.items():
        trace = []
        for budget in schedule(max_iter):
            start = time.process_time()
            W, H, n_iter = run(budget, 0.0)
            seconds = time.process_time() - start
            trace.append({"budget": budget, "n_iter": int(n_iter), "seconds": seconds,
                          "raw": f(W, H), "balanced": f(*balanced(W, H, lam, mu))})
        out["trace"][name] = trace
        out["labels"][f"{name}/final"] = np.argmax(H, axis=0)
        budget, tol = DEFAULT_STOP[name]
        start = time.process_time()
        W, H, n_iter = run(budget, tol)
        seconds = time.process_time() - start
        out["default"][name] = {"n_iter": int(n_iter), "seconds": seconds, "raw": f(W, H),
                                "balanced": f(*balanced(W, H, lam, mu))}
        out["labels"][f"{name}/default"] = np.argmax(H, axis=0)
        log(f"model {model.id} k={k} {name}: final {trace[-1]['balanced']:.6g} in "
            f"{trace[-1]['seconds']:.1f} s; default stop {n_iter} it, {seconds:.1f} s")
    best = min([t["balanced"] for trace in out["trace"].values() for t in trace]
               + [d["balanced"] for d in out["default"].values()])
    out["best"] = best
    for which in ("final", "default"):
        ref = out["labels"][f"hals/{which}"]
        for name in SOLVERS:
            target = out["default"][name] if which == "default" else out["trace"][name][-1]
            target["agreement"] = rand_agreement(out["labels"][f"{name}/{which}"], ref)
    del out["labels"]
    return out


def _power(value: float) -> str:
    """1e-3 -> "1e-3"."""
    return f"{value:.0e}".replace("e-0", "e-").replace("e+0", "e")


def stop_rule() -> str:
    """The default stopping rules in words, e.g. "multinmf tol 1e-3, sklearn tol 1e-4; 200 iterations"."""
    (ours_iter, ours_tol), (sk_iter, sk_tol) = DEFAULT_STOP["hals"], DEFAULT_STOP["sk-cd"]
    if ours_iter == sk_iter:
        return f"multinmf tol {_power(ours_tol)}, sklearn tol {_power(sk_tol)}; {ours_iter} iterations"
    return (f"multinmf tol {_power(ours_tol)}, {ours_iter} iterations; sklearn tol {_power(sk_tol)}, "
            f"{sk_iter} iterations")


def time_to(trace: list[dict], target: float) -> dict | None:
    return next((t for t in trace if t["balanced"] <= target), None)


def report(rows: list[dict], within: float, max_iter: int) -> list[str]:
    lines = header("NMF solvers on the same matrices", [
        "Per model: the proxy's Markov matrix S (n × n), k = the most frequent human segment count, "
        "the default (λ, μ), and one common NNDSVD start. `hals`/`anls`: `multinmf.nmf.sparse_nmf` "
        "(SNMF/R penalty λ/2 Σ_j ‖h_j‖₁² + μ/2 ‖W‖²); `sk-cd`/`sk-mu`: scikit-learn `NMF` (cd / mu) "
        "on the explicit S with `alpha_W=0`, `l1_ratio=1`, `alpha_H=λ/n` — an L1 penalty λ‖H‖₁ "
        "(= λ Σ_j ‖h_j‖₁, linear per column, not Σ_j ‖h_j‖₁²) and no penalty on W. Every result is "
        "scored with `multinmf.nmf.objective` (the SNMF/R objective): *raw*, and *balanced* = after "
        "the best rescaling (W a, H / a), which changes neither the fit nor the labels (sklearn, "
        "with W unpenalised, drifts in this gauge). Times are CPU seconds of a from-scratch run "
        "(tol = 0) at each budget of a ×1.5 schedule up to "
        f"{max_iter} iterations, so *time to target* is exact at the schedule's resolution; the target "
        f"is the best balanced objective reached by any solver (any run) + {100 * within:g} %. *Default "
        f"stop*: the solver's own rule ({stop_rule()}). "
        "*Agreement*: Rand index (1 = identical) of the argmax labels of H on the proxy with those "
        "of `hals` (final / default-stop runs). Gaps are (f − best) / best."])
    lines += ["## Summary (means over models)", "",
              "| solver | reached target | time to target (s) | final gap (balanced) | final gap (raw) "
              "| agreement (final) | default stop: iterations | seconds | gap | agreement |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name in SOLVERS:
        reached, times, gaps, raw_gaps, agree, d_it, d_s, d_gap, d_agree = ([] for _ in range(9))
        for r in rows:
            target = r["best"] + within * abs(r["best"])
            hit = time_to(r["trace"][name], target)
            reached.append(hit is not None)
            if hit is not None:
                times.append(hit["seconds"])
            final = r["trace"][name][-1]
            gaps.append((final["balanced"] - r["best"]) / abs(r["best"]))
            raw_gaps.append((final["raw"] - r["best"]) / abs(r["best"]))
            agree.append(final["agreement"])
            d = r["default"][name]
            d_it.append(d["n_iter"])
            d_s.append(d["seconds"])
            d_gap.append((d["balanced"] - r["best"]) / abs(r["best"]))
            d_agree.append(d["agreement"])
        lines.append(f"| {name} | {sum(reached)}/{len(rows)} | {fmt(mean_of(times), 2)} | "
                     f"{100 * mean_of(gaps):.2f} % | {100 * mean_of(raw_gaps):.2f} % | {fmt(mean_of(agree))} | "
                     f"{mean_of(d_it):.0f} | {fmt(mean_of(d_s), 2)} | {100 * mean_of(d_gap):.2f} % | "
                     f"{fmt(mean_of(d_agree))} |")
    lines += ["", "(time to target: mean over the models where the target was reached.)", "",
              "## Per model", "",
              "| id | category | n | k | solver | time to target (s) | iterations | final balanced f "
              "| final raw f | final agreement | default stop: it / s / balanced f / agreement |",
              "|---:|---|---:|---:|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        target = r["best"] + within * abs(r["best"])
        for name in SOLVERS:
            hit = time_to(r["trace"][name], target)
            final, d = r["trace"][name][-1], r["default"][name]
            lines.append(
                f"| {r['id']} | {r['category']} | {r['n']} | {r['k']} | {name} | "
                f"{fmt(hit['seconds'], 2) if hit else 'not reached'} | {hit['n_iter'] if hit else '–'} | "
                f"{final['balanced']:.6g} | {final['raw']:.6g} | {fmt(final['agreement'])} | "
                f"{d['n_iter']} / {d['seconds']:.2f} / {d['balanced']:.6g} / {fmt(d['agreement'])} |")
    lines += ["", "Start (NNDSVD) objective and the shared initialisation time (CPU s): " + "; ".join(
        f"{r['id']}: f₀ = {r['f_init']:.6g}, {r['init_seconds']:.2f} s, λ = {r['lam']:.2e}, μ = {r['mu']:.3g}"
        for r in rows) + "."]
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser(__doc__.splitlines()[0], seeds=1,
                         models_help="comma-separated model ids (default: the first model of each of "
                                     "the first four categories)")
    parser.add_argument("--max-iter", type=int, default=200, help="largest iteration budget")
    parser.add_argument("--within", type=float, default=0.01,
                        help="target: best final objective × (1 + within)")
    args = parser.parse_args(argv)
    limit_threads(1)
    models = select_models(args.psb, args.models, first_n=4)
    log(f"solvers: models {[m.id for m in models]}, budgets {schedule(args.max_iter)} "
        f"(--seeds is unused: one common NNDSVD start)")
    rows = run_parallel(run_model, [(m, args.max_iter, args.proxy_faces) for m in models], args.jobs)
    write_markdown(args.out / "solvers.md", report(rows, args.within, args.max_iter))
    return 0


if __name__ == "__main__":
    sys.exit(main())
