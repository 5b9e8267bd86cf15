"""Pictures: the rasteriser, the up-axis guess, the display copy, the PNG and ``multinmf render``."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from multinmf import render
from multinmf.cli import main
from multinmf.colors import label_colors
from multinmf.datasets import make
from multinmf.errors import MultinmfError, ParameterError
from multinmf.formats import load_mesh
from multinmf.formats.seg import write_seg
from multinmf.mesh import from_arrays

from conftest import shared_file


@pytest.fixture(scope="module")
def starfish():
    shape = make("starfish", n_faces=3000)
    return from_arrays(shape.vertices, shape.faces, "starfish.off"), shape.labels


@pytest.fixture(scope="module")
def starfish_files(tmp_path_factory, starfish):
    folder = tmp_path_factory.mktemp("render")
    mesh, seg = folder / "starfish.off", folder / "starfish.seg"
    assert main(["generate", "starfish", "--faces", "3000", "-o", str(mesh), "--seg", str(seg)]) == 0
    return mesh, seg


def _shading_matches(image: np.ndarray, color: np.ndarray, tolerance: float = 8.0) -> np.ndarray:
    """(h, w) bool: pixels that are ``color`` (RGB) times a brightness factor from AMBIENT to 1."""
    pixels = image.reshape(-1, 3).astype(np.float64)
    color = color.astype(np.float64)
    factor = pixels @ color / (color @ color)
    residual = np.linalg.norm(pixels - factor[:, None] * color, axis=1)
    ok = (residual < tolerance) & (factor >= render.AMBIENT - 0.02) & (factor <= 1.02)
    return ok.reshape(image.shape[:2])


def test_rasteriser_keeps_the_nearest_triangle_and_covers_its_area():
    # a big far triangle and a small near one in front of it; pixel centres at +0.5
    x = np.array([0.0, 40.0, 0.0, 10.0, 20.0, 10.0])
    y = np.array([0.0, 0.0, 40.0, 10.0, 10.0, 20.0])
    z = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    face = render._rasterise(x, y, z, np.array([[0, 1, 2], [3, 4, 5]]), 50, 50).reshape(50, 50)
    assert face[12, 12] == 1 and face[5, 5] == 0 and face[45, 45] == -1
    assert abs(np.count_nonzero(face == 1) - 50) <= 10  # 10 x 10 / 2 pixels
    assert abs(np.count_nonzero(face >= 0) - 800) <= 40  # 40 x 40 / 2 pixels, no holes
    # drawn the other way round the near triangle still wins
    flipped = render._rasterise(x, y, -z, np.array([[0, 1, 2], [3, 4, 5]]), 50, 50).reshape(50, 50)
    assert flipped[12, 12] == 0


def test_picture_has_the_width_a_known_background_and_every_region_colour(starfish):
    mesh, labels = starfish
    image = render.render_image(mesh, labels, width=1000)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[1] == 1000 and image.shape[2] == 3
    assert tuple(image[-1, -1]) == render.BACKGROUND and tuple(image[0, -1]) == render.BACKGROUND
    assert np.mean(np.all(image == render.BACKGROUND, axis=2)) > 0.3
    colors = label_colors(len(np.unique(labels)))
    for color in colors:
        assert np.count_nonzero(_shading_matches(image, color)) >= 30, color
    # the shading varies: the surface is not drawn in one flat colour
    body = image[_shading_matches(image, colors[0])]
    assert np.ptp(body.astype(int).sum(axis=1)) > 60


def test_picture_without_labels_is_neutral(starfish):
    mesh, _ = starfish
    image = render.render_image(mesh, None, width=800, caption="")
    drawn = ~np.all(image == render.BACKGROUND, axis=2)
    assert drawn.mean() > 0.1
    neutral = _shading_matches(image, np.array(render.NEUTRAL))
    assert neutral[drawn].mean() > 0.8  # the rest: outlines and their blend into the background
    assert not _shading_matches(image, label_colors(2)[1], tolerance=4.0).any()


def test_caption_is_a_strip_of_text_above_the_views(starfish):
    mesh, labels = starfish
    bare = render.render_image(mesh, labels, width=800, caption="")
    captioned = render.render_image(mesh, labels, width=800, caption="k = 6 · 6 regions")
    strip = captioned.shape[0] - bare.shape[0]
    assert strip > 10
    np.testing.assert_array_equal(captioned[strip:], bare)
    assert np.count_nonzero(captioned[:strip].max(axis=2) < 100) > 50
    assert render.caption_text(mesh, labels, k=6) == "starfish.off · k = 6 · 6 regions · 3,000 faces"


def test_a_mesh_far_from_the_origin_looks_the_same(starfish):
    mesh, labels = starfish
    far = from_arrays(mesh.vertices + [3e5, -2e5, 1e5], mesh.faces, mesh.name)
    near_image, far_image = (render.render_image(m, labels, width=800, up="z") for m in (mesh, far))
    assert near_image.shape == far_image.shape
    assert np.mean(np.abs(near_image.astype(int) - far_image.astype(int))) < 0.1  # float32 jitter: 0.8


def test_bad_width_up_and_labels_are_refused(starfish):
    mesh, labels = starfish
    with pytest.raises(ParameterError, match="width"):
        render.render_image(mesh, labels, width=799)
    with pytest.raises(ParameterError, match="up"):
        render.render_image(mesh, labels, up="w")
    with pytest.raises(MultinmfError, match="labels"):
        render.render_image(mesh, labels[:-1])
    with pytest.raises(MultinmfError, match=">= 0"):
        render.render_image(mesh, labels - 1)


@pytest.mark.parametrize("up", [0, 1, 2])
def test_up_axis_finds_the_legs_of_a_table_on_every_axis(up):
    vertices = make("table", n_faces=2000).vertices  # +z up
    # cyclic permutations of the axes are rotations: new axis `up` holds the old z
    rotated = vertices[:, {0: [2, 0, 1], 1: [1, 2, 0], 2: [0, 1, 2]}[up]]
    assert render.up_axis(rotated) == up
    assert render.up_axis(-rotated) == up


def test_up_can_be_given_as_a_name_or_an_index(starfish):
    mesh, _ = starfish
    assert render.resolve_up("Z", mesh.vertices) == render.resolve_up(2, mesh.vertices) == 2
    assert render.resolve_up(None, mesh.vertices) == render.up_axis(mesh.vertices)
    sideways = render.render_image(mesh, None, up="x", caption="", width=800)
    upright = render.render_image(mesh, None, up="z", caption="", width=800)
    assert sideways.shape != upright.shape or np.any(sideways != upright)


def test_display_copy_is_the_mesh_itself_when_small(tmp_path):
    path = tmp_path / "quads.off"
    # two quads: four triangles, labels per quad expand to their triangles
    path.write_text("OFF\n6 2 0\n0 0 0\n1 0 0\n2 0 0\n0 1 0\n1 1 0\n2 1 0\n4 0 1 4 3\n4 1 2 5 4\n")
    mesh = load_mesh(path)
    vertices, triangles, labels = render.display_copy(mesh, np.array([7, 3]))
    assert vertices.dtype == np.float32 and triangles.dtype == np.int32
    assert len(triangles) == 4 and list(labels) == [7, 7, 3, 3]
    assert render.display_copy(mesh, None)[2] is None


def test_display_copy_bounds_the_faces_and_keeps_the_regions():
    shape = make("starfish", n_faces=20000)
    mesh = from_arrays(shape.vertices, shape.faces)
    vertices, triangles, labels = render.display_copy(mesh, shape.labels, max_faces=2000)
    assert 1000 <= len(triangles) <= 2000 and len(labels) == len(triangles)
    assert set(np.unique(labels)) == set(np.unique(shape.labels))
    a, b, c = (vertices[triangles[:, i]].astype(np.float64) for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    share = np.bincount(labels, area) / area.sum()
    full_share = np.bincount(shape.labels, mesh.face_areas) / mesh.face_areas.sum()
    np.testing.assert_allclose(share, full_share, atol=0.02)


def test_render_png_writes_the_picture_atomically(starfish, tmp_path):
    mesh, labels = starfish
    out = tmp_path / "starfish.png"
    render.render_png(out, mesh, labels, width=900)
    with Image.open(out) as png:
        assert png.format == "PNG" and png.size[0] == 900 and png.mode == "RGB"
    assert [p.name for p in tmp_path.iterdir()] == ["starfish.png"]


def test_cli_render_writes_a_png(starfish_files, tmp_path, capsys):
    mesh, seg = starfish_files
    out = tmp_path / "out.png"
    assert main(["render", str(mesh), str(seg), "-o", str(out), "--width", "800", "-z", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    with Image.open(out) as png:
        assert png.size[0] == 800
        image = np.asarray(png.convert("RGB"))
    for color in label_colors(6):
        assert _shading_matches(image, color).any()
    assert main(["render", str(mesh), "-o", str(out), "--up", "y", "--caption", "plain"]) == 0
    assert "out.png" in capsys.readouterr().err


@pytest.mark.parametrize("problem", ["missing mesh", "missing seg", "short seg", "negative seg", "not png", "narrow",
                                     "bad up"])
def test_cli_render_bad_input_is_one_line_and_writes_nothing(starfish_files, tmp_path, capsys, problem):
    mesh, seg = starfish_files
    short, negative = tmp_path / "short.seg", tmp_path / "negative.seg"
    write_seg(short, np.zeros(10, dtype=int))
    write_seg(negative, np.full(3000, -1))
    out = tmp_path / "out.png"
    args = {"missing mesh": [str(tmp_path / "none.off"), "-o", str(out)],
            "missing seg": [str(mesh), str(tmp_path / "none.seg"), "-o", str(out)],
            "short seg": [str(mesh), str(short), "-o", str(out)],
            "negative seg": [str(mesh), str(negative), "-o", str(out)],
            "not png": [str(mesh), str(seg), "-o", str(tmp_path / "out.jpg")],
            "narrow": [str(mesh), "-o", str(out), "--width", "100"],
            "bad up": [str(mesh), "-o", str(out), "--up", "w"]}[problem]
    assert main(["render", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("multinmf: error: ") and err.count("\n") == 1
    if "seg" in problem:
        assert err.startswith(f"multinmf: error: {args[1]}: ")  # the message names the segmentation
    assert sorted(p.name for p in tmp_path.iterdir()) == ["negative.seg", "short.seg"]


def test_psb_model_renders_upright_with_its_regions(tmp_path):
    from multinmf.formats.seg import read_seg

    mesh = load_mesh(shared_file("psb/off/1.off"))
    labels = read_seg(shared_file("psb/seg/1/1_0.seg"))
    assert render.up_axis(mesh.vertices) == 2  # a standing human, z-up in this file
    image = render.render_image(mesh, labels, width=800)
    for color in label_colors(len(np.unique(labels))):
        assert _shading_matches(image, color).any()


def test_huge_label_ids_cost_no_memory(starfish, starfish_files, tmp_path):
    import tracemalloc

    mesh, labels = starfish
    huge = np.where(labels == 0, 10**12, labels)  # a .seg may hold any integer
    tracemalloc.start()
    try:
        image = render.render_image(mesh, huge, width=800)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200 << 20 and image.shape[1] == 800
    write_seg(tmp_path / "huge.seg", huge)
    path, _ = starfish_files
    assert main(["view", str(path), str(tmp_path / "huge.seg"), "-o", str(tmp_path / "v.html"), "--quiet"]) == 0
    assert main(["render", str(path), str(tmp_path / "huge.seg"), "-o", str(tmp_path / "v.png"), "--quiet"]) == 0
