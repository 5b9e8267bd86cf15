"""The default face limit: the memory budget over the measured peak memory per face."""

from __future__ import annotations

from multinmf.affinity import DEFAULT_MAX_MEMORY
from multinmf.mesh import BYTES_PER_FACE, face_limit
from multinmf.validation import parse_bytes

BIG_TEST_MESH_FACES = 10_650_688  # shared/tools/make_big.py ... 3 (issue 17)


def test_the_default_budget_admits_the_ten_million_face_test_mesh():
    assert face_limit(DEFAULT_MAX_MEMORY) >= BIG_TEST_MESH_FACES


def test_an_explicit_limit_wins_over_the_budget():
    assert face_limit("1GiB", max_faces=123) == 123
    assert face_limit("1GiB") == parse_bytes("1GiB") // BYTES_PER_FACE
