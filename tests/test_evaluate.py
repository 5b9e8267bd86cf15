"""The benchmark protocol on a tiny benchmark folder built from synthetic shapes."""

from __future__ import annotations

import numpy as np
import pytest

from multinmf import datasets
from multinmf.cli import main
from multinmf.evaluate import discover, evaluate_model, human_scores, mode_k, segmenter
from multinmf import load_mesh
from multinmf.formats.off import write_off
from multinmf.formats.seg import write_seg


@pytest.fixture(scope="module")
def psb(tmp_path_factory):
    root = tmp_path_factory.mktemp("psb")
    (root / "off").mkdir()
    rows = ["id\tcategory"]
    for model_id, name in (("1", "table"), ("2", "starfish")):
        shape = datasets.make(name, 1200)
        write_off(root / "off" / f"{model_id}.off", shape.vertices, shape.faces)
        seg = root / "seg" / model_id
        seg.mkdir(parents=True)
        write_seg(seg / f"{model_id}_0.seg", shape.labels)
        merged = np.where(shape.labels == shape.labels.max(), 0, shape.labels)  # one part fewer
        write_seg(seg / f"{model_id}_1.seg", merged)
        rows.append(f"{model_id}\t{name.title()}")
    (root / "models.tsv").write_text("\n".join(rows) + "\n")
    return root


def test_discover_reads_models_and_segmentations(psb):
    models = discover(psb)
    assert [m.id for m in models] == ["1", "2"] and models[0].category == "Table"
    assert [p.name for p in models[0].seg_paths] == ["1_0.seg", "1_1.seg"]


def test_protocol_runs_once_per_distinct_segment_count(psb):
    model = discover(psb, ["1"])[0]
    calls = []

    def run(mesh, ks):
        calls.append(ks)
        truth = np.loadtxt(model.seg_paths[0], dtype=int)
        merged = np.loadtxt(model.seg_paths[1], dtype=int)
        return {5: truth, 4: merged}

    row = evaluate_model(model, run)
    assert calls == [[4, 5]]
    assert row["ri"] == 0 and row["cd"] == 0  # each human compared with the run of its own count


def test_mode_runs_once_at_the_most_common_count_and_scores_every_human(psb):
    model = discover(psb, ["1"])[0]
    calls = []

    def run(mesh, ks):
        calls.append(ks)
        return {ks[0]: np.loadtxt(model.seg_paths[1], dtype=int)}

    row = evaluate_model(model, run, k_mode="mode")
    assert calls == [[4]]  # counts 5 and 4: a tie goes to the smaller
    assert row["k"] == "4" and row["regions"] == "4" and row["ri"] > 0  # the 5-segment human differs


@pytest.mark.parametrize("counts, expected", [([6, 6, 8, 8, 13], 6), ([3], 3), ([9, 5, 9, 2], 9)])
def test_mode_k(counts, expected):
    assert mode_k(counts) == expected


def test_human_row_is_leave_one_out(psb):
    model = discover(psb, ["1"])[0]
    scores = human_scores(model, load_mesh(model.mesh_path))
    assert 0 < scores["ri"] < 0.5 and scores["gce"] == pytest.approx(0, abs=1e-12)


def test_pipeline_scores_the_synthetic_parts_well(psb):
    # at k = 4 one of the table's four like legs joins the top, the humans' the last: which one is a
    # tie, and the thickness term breaks it for another leg (RI 0.22 against that segmentation)
    row = evaluate_model(discover(psb, ["1"])[0], segmenter("protocol", thickness=0.0))
    assert row["k"] == "4,5" and row["ri"] < 0.05


def test_evaluate_command_writes_tables(psb, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MULTINMF_CACHE", str(tmp_path / "cache"))
    assert main(["evaluate", "--psb", str(psb), "--out", str(tmp_path / "ev"), "--quiet"]) == 0
    table = (tmp_path / "ev" / "per_model.tsv").read_text().splitlines()
    assert table[0].startswith("id\tcategory\tfaces\tk\tregions\thuman_k\tcd") and len(table) == 3
    assert table[1].split("\t")[3:6] == ["4,5", "4,5", "4-5"]
    summary = (tmp_path / "ev" / "summary.md").read_text()
    assert "Human (leave-one-out)" in summary and "| Table | 1 |" in summary
    assert "Human (leave-one-out)" in capsys.readouterr().out
    assert len(list((tmp_path / "cache").glob("human_*.json"))) == 2


def test_auto_k_reports_how_often_k_is_in_the_human_range(psb, tmp_path, monkeypatch):
    monkeypatch.setenv("MULTINMF_CACHE", str(tmp_path / "cache"))
    assert main(["evaluate", "--psb", str(psb), "-k", "auto", "--out", str(tmp_path / "ev"), "--quiet"]) == 0
    rows = [line.split("\t") for line in (tmp_path / "ev" / "per_model.tsv").read_text().splitlines()[1:]]
    inside = 0
    for row in rows:
        low, high = map(int, row[5].split("-"))
        inside += low <= int(row[4]) <= high  # the regions of the one run per model
    summary = (tmp_path / "ev" / "summary.md").read_text()
    assert f"human segment counts: {inside} of 2 models" in summary


def test_unknown_model_is_refused(psb, tmp_path, capsys):
    assert main(["evaluate", "--psb", str(psb), "--models", "7", "--out", str(tmp_path)]) == 2
    assert "unknown model id(s) 7" in capsys.readouterr().err
