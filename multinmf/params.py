"""Every parameter of the segmentation pipeline, declared once: default, constraint and help text.

:class:`Params` is the single declaration. The estimator :class:`multinmf.NMFSegmenter`, the
keyword signatures and docstrings of the function twins (:mod:`multinmf.api`) and the pipeline
flags of every subcommand (:mod:`multinmf.cli.options`) are all derived from its fields, so a new
parameter is added here and nowhere else.
"""

from __future__ import annotations

import dataclasses
import inspect
import textwrap
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from .affinity import AFFINITIES, DEFAULT_MAX_MEMORY
from .errors import ParameterError
from .graph import ANGULAR_TERMS, DELTA, ETA, THICKNESS
from .labels import MIN_REGION_FRACTION
from .nmf import INITS, SOLVERS
from .validation import (MAX_SEED, check_choice, check_integer, check_non_negative, check_positive,
                         check_unit_interval, parse_bytes)

METHODS = ("nmf", "spectral")
RESOLUTIONS = ("multires", "full")

#: Stages a parameter acts in: ``prepare`` parameters shape the k-independent precompute (proxy,
#: distances, affinity); ``segment`` parameters act after it and may change from one k to the next.
PREPARE, SEGMENT = "prepare", "segment"


@dataclass(frozen=True)
class Spec:
    """How one parameter is checked, documented and read from a command line."""

    check: Callable[[str, Any], Any]  # (name, value) -> value; raises ParameterError
    help: str
    doc_type: str  # numpydoc type, e.g. "{'nmf', 'spectral'}" or "float, optional"
    stage: str
    parse: Callable[[str], Any] = str  # command-line text -> value (before ``check``)
    choices: tuple[str, ...] | None = None
    flag: str | None = None  # the command-line flag, when it is not --name-with-dashes


def _option(default: Any, spec: Spec) -> Any:
    return field(default=default, metadata={"spec": spec})


def _choice(default: str, choices: Sequence[str], help: str, stage: str = SEGMENT) -> Any:
    choices = tuple(choices)
    return _option(default, Spec(lambda name, value: check_choice(name, value, choices), help,
                                 "{" + ", ".join(repr(c) for c in choices) + "}", stage, choices=choices))


def _optional(check: Callable[[str, Any], Any]) -> Callable[[str, Any], Any]:
    return lambda name, value: None if value is None else check(name, value)


def _number(default: float | None, help: str, check: Callable = check_non_negative, stage: str = SEGMENT) -> Any:
    optional = default is None
    return _option(default, Spec(_optional(check) if optional else check, help,
                                 "float, optional" if optional else "float", stage, parse=float))


def _integer(default: int | None, help: str, low: int, high: int | None = None, stage: str = SEGMENT,
             flag: str | None = None) -> Any:
    def check(name: str, value: Any) -> int:
        return check_integer(name, value, low, high)

    optional = default is None
    return _option(default, Spec(_optional(check) if optional else check, help,
                                 "int, optional" if optional else "int", stage, parse=int, flag=flag))


def _switch(default: bool, help: str, stage: str = SEGMENT, flag: str | None = None) -> Any:
    def check(name: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise ParameterError(f"{name} must be True or False, got {value!r}")
        return value

    return _option(default, Spec(check, help, "bool", stage, flag=flag))


def _memory(default: str, help: str) -> Any:
    def check(name: str, value: Any) -> Any:
        parse_bytes(value)
        return value

    return _option(default, Spec(check, help, "int or str", PREPARE))


@dataclass(frozen=True)
class Params:
    """Every parameter of the pipeline, validated on construction.

    The fields' metadata (``Spec``) holds each constraint and help text; see
    :func:`numpydoc_parameters` for the documentation of all of them.
    """

    method: str = _choice("nmf", METHODS, "sparse NMF, or the spectral-clustering baseline of Liu & Zhang "
                          "on the same affinity")
    resolution: str = _choice(
        "multires", RESOLUTIONS, "multires: segment a decimated proxy, project and refine the boundaries at "
        "full resolution; full: the paper's dense method on every face (bounded by max_memory)", PREPARE)
    solver: str = _choice("hals", SOLVERS, "NMF solver: hierarchical ALS (fast), or the paper's alternating "
                          "non-negative least squares")
    affinity: str = _choice(
        "adaptive", AFFINITIES, "adaptive: Gaussians with one width and with a width per face, keeping the "
        "segmentation whose cuts follow concave creases; or one of them (gaussian, local); or the paper's "
        "reciprocal 1/G", PREPARE)
    sigma: float | None = _number(None, "width of the single-width Gaussian in distance units (default half "
                                  "the mean distance; ignored by local)", check_positive, PREPARE)
    delta: float = _number(DELTA, "weight of the geodesic term of the local distance, in [0, 1] (the rest "
                           "is angular)", check_unit_interval, PREPARE)
    eta: float = _number(ETA, "angular weight of convex edges (concave edges weigh 1)", stage=PREPARE)
    angular: str = _choice("angle", ANGULAR_TERMS, "angular term of the local distance: the dihedral angle, "
                           "which sums to the same bend at any face count, or the paper's 1 - cos", PREPARE)
    thickness: float | None = _number(None, "weight of the thickness-change term of the local distance, "
                                      "|log SDF_i - log SDF_j| over its mean (SDF: the shape diameter function); "
                                      f"0 leaves it out (default {THICKNESS} at multires, 0 at full resolution: "
                                      "the paper's distance)", stage=PREPARE)
    area_weighted: bool = _switch(False, "weight the affinity by face areas (for uneven triangulations)",
                                  PREPARE)
    sparsity: float | None = _number(None, "L1 penalty λ on the memberships H (default scaled to the matrix)")
    mu: float | None = _number(None, "Frobenius penalty μ on the basis W (default scaled to the matrix)")
    init: str = _choice("nndsvd", INITS, "NMF starting point (kmeans: k-means++ seeded k-means of the rows "
                        "of S)")
    n_init: int = _integer(1, "NMF runs, keeping the lowest objective (extra NNDSVD runs start from random "
                           "factors)", 1)
    max_iter: int | None = _integer(None, "most NMF iterations (default the solver's)", 1)
    tol: float | None = _number(None, "relative NMF objective decrease that stops the iterations (default "
                                "the solver's, 1e-3; 3e-3 for the multires proxy)")
    random_state: int = _integer(0, "seed of every random choice; equal seeds give equal labels", 0, MAX_SEED,
                                 flag="--seed")
    split_regions: bool = _switch(True, "split labels into connected regions")
    snap_creases: bool = _switch(True, "multires, on meshes made of patches between sharp creases (CAD "
                                 "parts): move boundaries that run beside a crease or across a patch "
                                 "(not along a fillet) onto the creases")
    min_region_fraction: float = _number(
        MIN_REGION_FRACTION, "merge regions smaller than this fraction of the surface area into a neighbour; "
        "components below it are left out of the proxy", check_unit_interval, PREPARE)
    proxy_faces: int = _integer(3000, "face count of the decimated proxy (multires)", 50, stage=PREPARE)
    refine: bool = _switch(True, "multires: refine the projected boundaries by a graph cut (off: keep the "
                           "projected labels)")
    patch_nmf: bool = _switch(False, "multires: re-estimate the band's memberships by patch-local NMF before "
                              "the graph cut")
    multilevel: bool = _switch(True, "multires: cut coarse groups of faces first and refine only near their "
                               "boundaries (dense meshes)")
    smoothing: float = _number(1.0, "graph-cut boundary smoothness λ (0 keeps the memberships' argmax)")
    band_width: float = _number(1.5, "half-width of the refinement band around boundaries, in proxy edge "
                                "lengths")
    patch_faces: int = _integer(600, "largest patch problem of the refinement, in faces", 50)
    max_memory: int | str = _memory(DEFAULT_MAX_MEMORY, "memory budget, e.g. 4GiB or 512MiB (bounds the "
                                    "dense matrix of the full-resolution method; a multires mesh over what "
                                    "fits in memory is segmented out of core, within it)")
    progress: bool = _switch(False, "show progress bars on stderr", flag="--quiet")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            f.metadata["spec"].check(f.name, getattr(self, f.name))

    def affinity_options(self) -> dict[str, Any]:
        """The keywords of :func:`multinmf.affinity.prepare_affinities`."""
        return dict(affinity=self.affinity, sigma=self.sigma, delta=self.delta, eta=self.eta,
                    angular=self.angular, thickness=self.local_thickness, area_weighted=self.area_weighted,
                    max_memory=self.max_memory, progress=self.progress)

    @property
    def local_thickness(self) -> float:
        """The weight of the thickness term: ``thickness``, or by default :data:`THICKNESS` at
        multires and 0 (the paper's local distance) at full resolution."""
        if self.thickness is not None:
            return self.thickness
        return THICKNESS if self.resolution == "multires" else 0.0

    def to_json(self) -> dict[str, Any]:
        """The parameters that shape a result (not ``progress``; the thickness weight in effect), for
        JSON summaries."""
        shaping = {key: value for key, value in dataclasses.asdict(self).items() if key != "progress"}
        return {**shaping, "thickness": self.local_thickness}


def make_params(params: dict[str, Any], base: Params | None = None) -> Params:
    """:class:`Params` from keyword arguments (over ``base``), refusing unknown names."""
    unknown = sorted(set(params) - set(DEFAULTS))
    if unknown:
        raise ParameterError(f"unknown parameter(s): {', '.join(unknown)}")
    return dataclasses.replace(base, **params) if base is not None else Params(**params)


def specs() -> dict[str, Spec]:
    """Every parameter's :class:`Spec`, in declaration order."""
    return {f.name: f.metadata["spec"] for f in dataclasses.fields(Params)}


#: Default value of every parameter, by name.
DEFAULTS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(Params)}


def keyword_parameters() -> list[inspect.Parameter]:
    """Every parameter as a keyword-only ``inspect.Parameter`` with its default and type."""
    return [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default, annotation=f.type)
            for f in dataclasses.fields(Params)]


def numpydoc_parameters() -> str:
    """The numpydoc ``Parameters`` entries of every parameter (names at column 0)."""
    entries = []
    for name, spec in specs().items():
        default = DEFAULTS[name]
        head = f"{name} : {spec.doc_type}" + ("" if default is None else f", default {default!r}")
        body = textwrap.fill(spec.help[0].upper() + spec.help[1:] + ".", 92, initial_indent="    ",
                             subsequent_indent="    ")
        entries.append(f"{head}\n{body}")
    return "\n".join(entries)
