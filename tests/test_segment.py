"""End-to-end behaviour of the pipeline on synthetic shapes with known parts."""

from __future__ import annotations

import json
import numpy as np
import pytest
import trimesh

from sklearn.base import clone

from multinmf import NMFSegmenter, SegmentationSolver, datasets, segment, segment_many
from multinmf.errors import MemoryBudgetError, ParameterError
from multinmf.cli import main
from multinmf.formats.off import write_off
from multinmf.metrics import compare

SHAPES = ("starfish", "table", "hand")


@pytest.fixture(scope="module", params=SHAPES)
def shape(request):
    return datasets.make(request.param, 3000)


def rand_error(shape, labels) -> float:
    return compare(shape.vertices, shape.faces, labels, shape.labels)["ri"]


@pytest.fixture(scope="module")
def solver(shape):
    return SegmentationSolver(shape.vertices, shape.faces, resolution="full", affinity="gaussian")


@pytest.mark.parametrize("init", ["nndsvd", "random"])
def test_full_resolution_recovers_the_parts_for_five_seeds(shape, solver, init):
    errors = [rand_error(shape, solver.segment(shape.n_parts, random_state=seed, init=init).labels)
              for seed in range(5)]
    assert max(errors) <= 0.05, errors


def test_restarts_keep_the_lowest_objective(shape, solver):
    single = [solver.segment(shape.n_parts, init=init, random_state=seed).objective[-1]
              for init, seed in (("nndsvd", 0), ("random", 1), ("random", 2))]
    best = solver.segment(shape.n_parts, n_init=3)
    assert best.objective[-1] == min(single)
    assert best.params["n_init"] == 3


def test_default_pipeline_recovers_the_parts(shape):
    result = segment(shape.vertices, shape.faces, shape.n_parts)
    assert rand_error(shape, result.labels) <= 0.05
    assert result.n_regions == shape.n_parts


def test_solvers_reach_the_same_objective_and_labels(shape, solver):
    hals, anls = (solver.segment(shape.n_parts, solver=s, tol=1e-5, max_iter=400) for s in ("hals", "anls"))
    assert abs(hals.objective[-1] - anls.objective[-1]) <= 0.01 * anls.objective[-1]
    agreement = 1 - compare(shape.vertices, shape.faces, hals.labels, anls.labels)["ri"]
    assert agreement >= 0.95
    for result in (hals, anls):
        assert np.all(np.diff(result.objective) <= 1e-9 * result.objective[:-1])


@pytest.fixture(scope="module")
def large_hand():
    return datasets.make("hand", 20000)


@pytest.mark.parametrize("method", ["nmf", "spectral"])
def test_multires_segments_a_mesh_larger_than_its_proxy(large_hand, method):
    result = segment(large_hand.vertices, large_hand.faces, large_hand.n_parts, method=method)
    assert result.info["proxy_faces"] <= 3100 and result.info["band_faces"] > 0
    assert result.labels.shape == (len(large_hand.faces),)
    assert result.memberships.shape == (large_hand.n_parts, len(large_hand.faces))
    assert rand_error(large_hand, result.labels) <= 0.05


def test_refinement_does_not_worsen_projected_boundaries(large_hand):
    refined, projected = (segment(large_hand.vertices, large_hand.faces, large_hand.n_parts,
                                  refine=flag) for flag in (True, False))
    assert rand_error(large_hand, refined.labels) <= rand_error(large_hand, projected.labels) + 1e-3


def test_several_components_all_get_labels():
    a, b = datasets.make("table", 1500), datasets.make("starfish", 1500)
    V = np.vstack([a.vertices, b.vertices + [10.0, 0, 0]])
    F = np.vstack([a.faces, b.faces + len(a.vertices)])
    for resolution, proxy in (("full", 3000), ("multires", 1000)):
        result = segment(V, F, 4, resolution=resolution, proxy_faces=proxy)
        first, second = result.labels[: len(a.faces)], result.labels[len(a.faces):]
        assert not set(first) & set(second), "a region spans two components"
        assert len(result.labels) == len(F)


def test_estimator_matches_function_and_accepts_trimesh():
    shape = datasets.make("table", 1500)
    estimator = NMFSegmenter(n_segments=5, random_state=3).fit(
        trimesh.Trimesh(shape.vertices, shape.faces, process=False))
    direct = segment(shape.vertices, shape.faces, 5, random_state=3)
    np.testing.assert_array_equal(estimator.labels_, direct.labels)
    assert estimator.memberships_.shape == (5, 1500)
    np.testing.assert_allclose(estimator.memberships_.sum(axis=0), 1, atol=1e-5)
    assert estimator.memberships_.min() > 0
    assert estimator.n_iter_ == len(estimator.objective_) - 1
    assert {"nmf", "labels"} <= set(estimator.timings_)
    assert estimator.get_params()["random_state"] == 3
    assert estimator.set_params(random_state=4).random_state == 4


def test_estimator_follows_the_scikit_learn_conventions():
    estimator = NMFSegmenter(6, random_state=2, affinity="local")
    assert repr(estimator) == "NMFSegmenter(affinity='local', n_segments=6, random_state=2)"
    copy = clone(estimator)
    assert copy is not estimator and copy.get_params() == estimator.get_params()
    with pytest.raises(TypeError, match="seed"):
        NMFSegmenter(seed=1)


def test_signatures_list_every_parameter_explicitly():
    import inspect

    names = set(NMFSegmenter().get_params()) - {"n_segments"}
    for function in (segment, segment_many, SegmentationSolver):
        parameters = inspect.signature(function).parameters
        assert names <= set(parameters), function
        assert all(p.kind is not p.VAR_KEYWORD for p in parameters.values()), function
        assert all(f"{name} :" in function.__doc__ for name in names), function


def test_solver_reuses_its_precompute_across_k():
    shape = datasets.make("table", 1500)
    solver = SegmentationSolver(shape.vertices, shape.faces)
    problems = solver.problems
    for k in (3, 5):
        np.testing.assert_array_equal(solver.segment(k).labels, segment(shape.vertices, shape.faces, k).labels)
    assert solver.problems is problems
    other_seed = solver.segment(5, random_state=1, smoothing=0.5)
    assert other_seed.params["random_state"] == 1 and other_seed.params["smoothing"] == 0.5
    with pytest.raises(ParameterError, match="proxy_faces shape the solver's precompute"):
        solver.segment(5, proxy_faces=1000)


def test_k_list_reuses_the_distances_and_matches_single_runs():
    shape = datasets.make("table", 1500)
    many = segment_many(shape.vertices, shape.faces, [3, 5], resolution="full")
    for k, result in zip([3, 5], many):
        single = segment(shape.vertices, shape.faces, k, resolution="full")
        np.testing.assert_array_equal(result.labels, single.labels)
        assert result.n_segments == k


def test_regions_are_numbered_by_decreasing_area():
    shape = datasets.make("table", 1500)
    result = segment(shape.vertices, shape.faces, 5)
    areas = np.bincount(result.labels, weights=trimesh.Trimesh(shape.vertices, shape.faces).area_faces)
    assert np.all(np.diff(areas) <= 0)


def test_memory_budget_refuses_full_resolution_with_a_clear_message():
    shape = datasets.make("table", 1500)
    with pytest.raises(MemoryBudgetError, match=r"1500 faces need about .* over the 1.0 MiB budget.*multires"):
        segment(shape.vertices, shape.faces, 5, resolution="full", max_memory="1MiB")


@pytest.mark.parametrize("params, message", [
    (dict(n_segments=0), "at least 1"),
    (dict(n_segments=2.5), "must be an integer"),
    (dict(n_segments=10**6), "exceeds the number of faces"),
    (dict(method="kmeans"), "method must be one of"),
    (dict(angular="sine"), "angular must be one of"),
    (dict(delta=-1.0), "delta must be a non-negative"),
    (dict(sparsity=float("nan")), "sparsity must be a non-negative"),
    (dict(proxy_faces=10), "proxy_faces must be at least 50"),
    (dict(random_state=2**32), "random_state must be at most"),
    (dict(colour="red"), "unknown parameter"),
])
def test_bad_parameters_are_refused(params, message):
    shape = datasets.make("table", 1000)
    params = {"n_segments": 3, **params}
    with pytest.raises(ParameterError, match=message):
        segment(shape.vertices, shape.faces, **params)


def test_docstring_examples_run():
    import doctest

    import multinmf
    import multinmf.api

    for module in (multinmf, multinmf.api):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module


def test_fewer_regions_than_k_say_why(tmp_path, capsys):
    shape = datasets.make("table", 600)
    result = segment(shape.vertices, shape.faces, 12, progress=False)
    assert result.n_regions < 12 and "merged" in result.summary()["fewer_regions"]
    assert "fewer_regions" not in segment(shape.vertices, shape.faces, 5, progress=False).summary()
    mesh = tmp_path / "table.off"
    write_off(mesh, shape.vertices, shape.faces)
    assert main(["segment", str(mesh), "-k", "12", "-o", str(tmp_path / "o.ply"), "--json", str(tmp_path / "o.json")]) == 0
    assert "warning: k=12 gave fewer regions" in capsys.readouterr().err
    assert json.loads((tmp_path / "o.json").read_text())["fewer_regions"]


def test_rank_is_shared_by_area_with_largest_remainders():
    from multinmf.factorize import allot_rank

    ranks = allot_rank(np.array([0.89, 0.054, 0.022, 0.006]), np.array([9000, 500, 200, 60]), 6)
    assert ranks.tolist() == [6, 0, 0, 0]
    assert allot_rank(np.array([3.0, 1.0]), np.array([100, 100]), 4).tolist() == [3, 1]
    assert allot_rank(np.array([0.5, 0.3, 0.2]), np.array([100, 100, 100]), 5).tolist() == [3, 1, 1]
    assert allot_rank(np.array([0.9, 0.1]), np.array([2, 100]), 6).tolist() == [2, 4]  # no more factors than faces


def test_small_components_do_not_take_factors_from_the_body():
    body = datasets.make("starfish", 3000)
    pebble = trimesh.creation.icosphere(2, radius=0.15)
    pebble.vertices += body.vertices.max(axis=0) + 1.0
    V = np.vstack([body.vertices, pebble.vertices])
    F = np.vstack([body.faces, pebble.faces + len(body.vertices)])
    result = segment(V, F, 6, progress=False)
    on_body = result.labels[:len(body.faces)]
    assert len(np.unique(on_body)) == 6  # the star's six parts, as without the pebble
    assert len(np.unique(result.labels[len(body.faces):])) == 1
    assert result.n_regions == 7 and "components" in result.summary()["more_regions"]
    assert result.summary()["component_ranks"] in ([6, 0], [0, 6])


def _shared_meshes() -> list[str]:
    from conftest import DATA

    names = sorted(f"meshes/{p.name}" for p in (DATA / "meshes").glob("*")) if (DATA / "meshes").is_dir() else []
    names += sorted(f"psb/off/{p.name}" for p in (DATA / "psb" / "off").glob("*.off")) if (DATA / "psb").is_dir() else []
    return names or ["meshes/<absent>"]


@pytest.mark.parametrize("name", _shared_meshes())
def test_proxy_pieces_of_a_component_cost_no_factor(name):
    """Decimation can split a connected component (it does on the ogre: its 5 % loincloth comes out
    in three pieces); the pieces beyond the largest one of each mesh component get no factor of
    their own at k = 4..8, so they never take the rank from the parts."""
    from conftest import shared_file

    from multinmf.factorize import allot_rank
    from multinmf.formats import load_mesh
    from multinmf.graph import dual_graph
    from multinmf.multires import build_proxy
    from multinmf.params import DEFAULTS

    mesh = load_mesh(shared_file(name)).normalized
    graph = dual_graph(mesh)
    _, component = graph.components()
    proxy = build_proxy(mesh, graph, DEFAULTS["proxy_faces"], DEFAULTS["min_region_fraction"])
    n_pieces, piece = dual_graph(proxy.mesh).components()
    area = np.bincount(component, weights=mesh.face_areas)
    kept = (area >= DEFAULTS["min_region_fraction"] * area.sum())[component] | (component == np.argmax(area))
    source = np.zeros(proxy.mesh.n_faces, dtype=np.int64)
    source[proxy.nearest[kept]] = component[kept]  # the mesh component each proxy face stands for
    piece_area = np.bincount(piece, weights=proxy.mesh.face_areas, minlength=n_pieces)
    piece_source = source[np.unique(piece, return_index=True)[1]]
    largest = {}
    for p in np.argsort(-piece_area, kind="stable"):
        largest.setdefault(int(piece_source[p]), int(p))
    extra = np.ones(n_pieces, dtype=bool)
    extra[list(largest.values())] = False
    for k in range(4, 9):
        ranks = allot_rank(piece_area, np.bincount(piece, minlength=n_pieces), k)
        assert ranks[extra].sum() == 0, (k, ranks[extra])
