"""The HTML viewer: what the page embeds, the ``view`` command, and the page in a real browser."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from multinmf.cli import main
from multinmf.colors import label_colors
from multinmf.datasets import make
from multinmf.errors import MeshError, ParameterError
from multinmf.formats import load_mesh, write_labelled_mesh
from multinmf.formats.ply import read_face_labels, write_ply
from multinmf.formats.seg import write_seg
from multinmf.mesh import from_arrays
from multinmf.viewer import THREE_MODULES, write_viewer

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: Width of the page's side panel (``aside`` in viewer_assets/viewer.html): the view is to its right.
PANEL_WIDTH = 280
WINDOW = (1000, 800)
#: Headless Chromium with software WebGL (SwiftShader through ANGLE), and no network at all.
BROWSER_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--host-resolver-rules=MAP * ~NOTFOUND", f"--window-size={WINDOW[0]},{WINDOW[1]}",
    "--virtual-time-budget=15000",
]
#: Palette colours of the second labeling of the browser page (labels 6, 7, 8), absent from the first.
SECOND_LABELS = (6, 7, 8)


@pytest.fixture(scope="module")
def starfish():
    shape = make("starfish", n_faces=2000)
    return from_arrays(shape.vertices, shape.faces, "starfish.off"), shape.labels


def page_data(path: Path) -> dict:
    match = re.search(r'<script type="application/json" id="multinmf-data">(.*?)</script>', path.read_text(), re.S)
    return json.loads(match.group(1))


def decoded(text: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=dtype)


def test_page_embeds_the_mesh_and_the_regions_of_every_labeling(starfish, tmp_path):
    mesh, labels = starfish
    write_viewer(tmp_path / "v.html", mesh, [("k = 6", labels), ("k = 2", labels % 2)])
    data = page_data(tmp_path / "v.html")
    assert data["mesh"]["faces"] == data["mesh"]["display_triangles"] == mesh.n_faces
    positions = decoded(data["positions"], "<f4").reshape(-1, 3)
    low, high = mesh.vertices.min(0), mesh.vertices.max(0)
    np.testing.assert_allclose(positions, (mesh.vertices - (low + high) / 2) / np.linalg.norm(high - low), atol=1e-6)
    np.testing.assert_array_equal(decoded(data["triangles"], "<u4").reshape(-1, 3), mesh.faces)
    for labeling, expected in zip(data["labelings"], (labels, labels % 2)):
        regions = labeling["regions"]
        ids = np.unique(expected)
        assert regions["ids"] == ids.tolist()
        assert regions["faces"] == np.bincount(expected)[ids].tolist()
        np.testing.assert_allclose(regions["areas"], np.bincount(expected, weights=mesh.face_areas)[ids])
        assert regions["colors"] == ["#%02x%02x%02x" % tuple(c) for c in label_colors(ids[-1] + 1)[ids]]
        assert labeling["dtype"] == "uint8"
        np.testing.assert_array_equal(ids[decoded(labeling["labels"], "u1")], expected)
    assert [labeling["name"] for labeling in data["labelings"]] == ["k = 6", "k = 2"]


def test_polygon_faces_are_counted_as_the_file_faces(tmp_path):
    grid = ["OFF", "8 3 0"] + [f"{x} {y} 0" for y in (0, 1) for x in range(4)]
    grid += [f"4 {i} {i + 1} {i + 5} {i + 4}" for i in range(3)]
    (tmp_path / "quads.off").write_text("\n".join(grid) + "\n")
    mesh = load_mesh(tmp_path / "quads.off")
    write_viewer(tmp_path / "v.html", mesh, [("two", np.array([4, 4, 9]))])
    data = page_data(tmp_path / "v.html")
    regions = data["labelings"][0]["regions"]
    assert (regions["ids"], regions["faces"], regions["areas"]) == ([4, 9], [2, 1], [2.0, 1.0])
    assert data["mesh"]["faces"] == 3 and data["mesh"]["display_triangles"] == 6
    np.testing.assert_array_equal(decoded(data["labelings"][0]["labels"], "u1"), [0, 0, 0, 0, 1, 1])


def test_page_is_self_contained(starfish, tmp_path):
    mesh, labels = starfish
    write_viewer(tmp_path / "v.html", mesh, [("k = 6", labels)])
    page = (tmp_path / "v.html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?[a-z]*:?//|@import|url\(""", page, re.I)
    assert "<link" not in page and "<iframe" not in page
    import_map = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page, re.S).group(1))["imports"]
    assert set(import_map) == set(THREE_MODULES)
    page_modules = re.findall(r'<script type="module">(.*?)</script>', page, re.S)
    for url in import_map.values():
        assert url.startswith("data:text/javascript;base64,")
    for code in page_modules + [base64.b64decode(url.split(",", 1)[1]).decode() for url in import_map.values()]:
        specifiers = re.findall(r"""(?:\bfrom\s*|\bimport\s*\(?\s*)["']([^"']+)["']""", code)
        assert set(specifiers) <= set(import_map), specifiers


def test_large_mesh_is_shown_through_a_bounded_display_copy(tmp_path):
    shape = make("starfish", n_faces=6000)
    mesh = from_arrays(shape.vertices, shape.faces, "big.off")
    write_viewer(tmp_path / "small.html", mesh, [("k = 6", shape.labels)], max_faces=1000)
    write_viewer(tmp_path / "full.html", mesh, [("k = 6", shape.labels)])
    data = page_data(tmp_path / "small.html")
    assert data["mesh"]["display_triangles"] <= 1000 < data["mesh"]["triangles"] == 6000
    shown = decoded(data["labelings"][0]["labels"], "u1")
    corners = decoded(data["positions"], "<f4").reshape(-1, 3)[decoded(data["triangles"], "<u4").reshape(-1, 3)]
    assert len(shown) == len(corners) == data["mesh"]["display_triangles"]
    regions = data["labelings"][0]["regions"]
    assert regions["faces"] == np.bincount(shape.labels).tolist()  # sizes of the full mesh
    display_areas = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    shares = np.bincount(shown, weights=display_areas, minlength=6) / display_areas.sum()
    np.testing.assert_allclose(shares, np.array(regions["areas"]) / sum(regions["areas"]), atol=0.02)
    assert (tmp_path / "small.html").stat().st_size < (tmp_path / "full.html").stat().st_size


def test_title_and_names_cannot_break_out_of_the_page(starfish, tmp_path):
    mesh, labels = starfish
    name = "</script><script>alert(1)</script>"
    write_viewer(tmp_path / "v.html", mesh, [(name, labels)], title="<b>R&D</b>")
    page = (tmp_path / "v.html").read_text()
    assert "<b>" not in page and "&lt;b&gt;R&amp;D&lt;/b&gt;" in page
    assert "alert" not in page.split('id="multinmf-data">')[0] and page.count("</script>") == page.count("<script")
    assert page_data(tmp_path / "v.html")["labelings"][0]["name"] == name


@pytest.mark.parametrize("labels, message", [
    (np.zeros(5, dtype=int), "has 5 labels for 2000 faces"),
    (np.zeros(2000), "float64 labels, not integers"),
    (np.full(2000, -1), "negative label"),
])
def test_bad_labels_are_refused(starfish, tmp_path, labels, message):
    mesh, _ = starfish
    with pytest.raises(ParameterError, match=message):
        write_viewer(tmp_path / "v.html", mesh, [("bad", labels)])
    with pytest.raises(ParameterError, match="at least one labeling"):
        write_viewer(tmp_path / "v.html", mesh, [])
    assert not (tmp_path / "v.html").exists()


def test_face_labels_are_read_back_from_a_labelled_ply(starfish, tmp_path):
    mesh, labels = starfish
    write_labelled_mesh(tmp_path / "labelled.ply", mesh, labels)
    np.testing.assert_array_equal(read_face_labels(tmp_path / "labelled.ply"), labels)
    write_ply(tmp_path / "plain.ply", mesh.vertices, mesh.faces)
    assert read_face_labels(tmp_path / "plain.ply") is None
    ascii_ply = "ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nproperty list uchar int vertex_indices\n" \
                "property int label\nend_header\n"
    (tmp_path / "ascii.ply").write_text(ascii_ply)
    with pytest.raises(MeshError, match="binary PLY"):
        read_face_labels(tmp_path / "ascii.ply")


def test_view_command_writes_one_page_for_several_seg_files(starfish, tmp_path, capsys):
    mesh, labels = starfish
    write_ply(tmp_path / "star.ply", mesh.vertices, mesh.faces)
    write_seg(tmp_path / "a.seg", labels)
    write_seg(tmp_path / "b.seg", labels % 3)
    assert main(["view", str(tmp_path / "star.ply"), str(tmp_path / "a.seg"), str(tmp_path / "b.seg"),
                 "-o", str(tmp_path / "star.html"), "--title", "Star"]) == 0
    assert f"wrote {tmp_path / 'star.html'}" in capsys.readouterr().err
    data = page_data(tmp_path / "star.html")
    assert [labeling["name"] for labeling in data["labelings"]] == ["k = 6 (a.seg)", "k = 3 (b.seg)"]
    assert "<title>Star</title>" in (tmp_path / "star.html").read_text()


def test_view_command_reads_the_labels_of_a_segment_ply(starfish, tmp_path, capsys):
    mesh, labels = starfish
    write_labelled_mesh(tmp_path / "seg.ply", mesh, labels)
    assert main(["view", str(tmp_path / "seg.ply"), "-o", str(tmp_path / "seg.html"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    labeling = page_data(tmp_path / "seg.html")["labelings"][0]
    assert labeling["name"] == "k = 6" and labeling["regions"]["faces"] == np.bincount(labels).tolist()


@pytest.mark.parametrize("case, culprit", [
    ("missing mesh", "nothing.off"), ("short seg", "short.seg"), ("png output", "out.png"),
    ("unlabelled ply", "plain.ply"), ("off without seg", "star.off"),
])
def test_view_command_refuses_bad_input_in_one_line(starfish, tmp_path, capsys, case, culprit):
    mesh, labels = starfish
    write_ply(tmp_path / "plain.ply", mesh.vertices, mesh.faces)
    (tmp_path / "star.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    write_seg(tmp_path / "short.seg", labels[:10])
    argv = {"missing mesh": ["nothing.off"], "short seg": ["plain.ply", "short.seg"], "png output": ["plain.ply"],
            "unlabelled ply": ["plain.ply"], "off without seg": ["star.off"]}[case]
    output = tmp_path / ("out.png" if case == "png output" else "out.html")
    assert main(["view", *(str(tmp_path / arg) for arg in argv), "-o", str(output)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("multinmf: error: ") and culprit in err
    assert not output.exists()


# --- the page in a browser ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browse(starfish, tmp_path_factory):
    """Open the page of the starfish (labelings ``k = 6`` and ``k = 3``, labels 6-8) at a URL
    fragment: ``(state marker, DOM, screenshot (h, w, 3) uint8)``, one browser run per fragment."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium) to test the page in")
    image_module = pytest.importorskip("PIL.Image")
    mesh, labels = starfish
    directory = tmp_path_factory.mktemp("viewer")
    page = directory / "starfish.html"
    write_viewer(page, mesh, [("k = 6", labels), ("k = 3", labels % 3 + SECOND_LABELS[0])])
    runs: dict[tuple[Path, str], tuple[str, str, np.ndarray]] = {}

    def run(fragment: str = "", path: Path = page) -> tuple[str, str, np.ndarray]:
        if (path, fragment) not in runs:
            shot = directory / f"shot{len(runs)}.png"
            result = subprocess.run(
                [CHROMIUM, *BROWSER_FLAGS, f"--user-data-dir={directory / f'profile{len(runs)}'}",
                 f"--screenshot={shot}", "--dump-dom", f"{path.as_uri()}#{fragment}"],
                capture_output=True, text=True, timeout=60)
            marker = re.search(r'<html[^>]*data-multinmf="([^"]*)"', result.stdout)
            state = marker.group(1) if marker else f"no page ({result.stderr[-300:]})"
            image = np.asarray(image_module.open(shot).convert("RGB")) if shot.exists() else np.zeros((1, 1, 3))
            runs[path, fragment] = (state, result.stdout, image)
        return runs[path, fragment]

    run.page = page
    return run


def shows(pixels: np.ndarray, color) -> np.ndarray:
    """Which of the (..., 3) RGB ``pixels`` show ``color`` under the page's shading: a multiple
    from 0.3 to 1 of it, within a few levels."""
    pixels, color = pixels.reshape(-1, 3).astype(float), np.asarray(color, dtype=float)
    shade = pixels @ color / (color @ color)
    residual = np.linalg.norm(pixels - shade[:, None] * color, axis=1)
    return (shade > 0.3) & (shade < 1.02) & (residual < 8)


def coverage(image: np.ndarray, color) -> float:
    """Fraction of the view's pixels (right of the side panel) showing ``color``."""
    return float(np.mean(shows(image[:, PANEL_WIDTH + 10:], color)))


def test_browser_draws_every_region_in_its_palette_colour(browse):
    state, _, image = browse()
    assert state == "ready"
    assert image.shape == (WINDOW[1], WINDOW[0], 3)
    palette = label_colors(max(SECOND_LABELS) + 1)
    for label in range(6):
        assert coverage(image, palette[label]) > 0.002, label
    for label in SECOND_LABELS:
        assert coverage(image, palette[label]) < 0.0002, label


@pytest.mark.parametrize("label", [0, 3])
def test_browser_click_tells_the_region_under_the_pointer(browse, starfish, label):
    from scipy.ndimage import binary_erosion

    mesh, labels = starfish
    _, _, image = browse()
    view = image[:, PANEL_WIDTH:]
    inside = binary_erosion(shows(view, label_colors(6)[label]).reshape(view.shape[:2]), iterations=3)
    ys, xs = np.nonzero(inside)  # click well inside the region, near its middle
    nearest = np.argmin(np.hypot(ys - ys.mean(), xs - xs.mean()))
    # The click goes in as its offset from the view's centre in view heights: Chromium lays the page
    # out in a smaller viewport than the screenshot's (1000x657 in version 156), which moves
    # fractions of the view but not such offsets.
    height, width = view.shape[:2]
    offset = (xs[nearest] + 0.5 - width / 2) / height, (ys[nearest] + 0.5 - height / 2) / height
    state, dom, _ = browse(f"pick={offset[0]:.5f},{offset[1]:.5f}")
    assert state == "ready"
    info = re.search(r'<div id="info" data-region="(\d+)" data-faces="(\d+)" data-area="([\d.e-]+)">([^<]*)', dom)
    region, faces, area = int(info.group(1)), int(info.group(2)), float(info.group(3))
    assert region == label
    assert faces == np.sum(labels == label) and f"region {label}: {faces:,} faces" in info.group(4)
    assert area == pytest.approx(mesh.face_areas[labels == label].sum())
    assert '<tr data-region="%d" class="selected">' % label in dom


def test_browser_hides_a_region_unticked_in_the_legend(browse):
    state, dom, image = browse("hide=0,3")
    assert state == "ready"
    palette = label_colors(6)
    assert coverage(image, palette[0]) < 0.0002 and coverage(image, palette[3]) < 0.0002
    for label in (1, 2, 4, 5):
        assert coverage(image, palette[label]) > 0.002, label
    assert re.findall(r'<tr data-region="(\d+)" class="off">', dom) == ["0", "3"]


def test_browser_slider_shows_the_second_labeling(browse):
    state, dom, image = browse("labeling=1")
    assert state == "ready"
    assert '<output id="labeling-name">k = 3</output>' in dom
    palette = label_colors(max(SECOND_LABELS) + 1)
    for label in SECOND_LABELS:
        assert coverage(image, palette[label]) > 0.002, label
    for label in range(6):
        assert coverage(image, palette[label]) < 0.0002, label


def _corrupt_data(page: str) -> str:
    return page.replace('"positions":"', '"positions":"%%', 1)


def _corrupt_module(page: str) -> str:
    url = "data:text/javascript;base64," + base64.b64encode(b"export const OrbitControls = ;").decode()
    return re.sub(r'("three/addons/controls/OrbitControls.js":")[^"]*', lambda match: match.group(1) + url, page)


@pytest.mark.parametrize("corrupt, message", [(_corrupt_data, "Failed to fetch"), (_corrupt_module, "SyntaxError")])
def test_browser_reports_a_javascript_error(browse, tmp_path, corrupt, message):
    broken = tmp_path / "broken.html"
    broken.write_text(corrupt(browse.page.read_text()))
    state, _, _ = browse(path=broken)
    assert state.startswith("error: ") and message in state
