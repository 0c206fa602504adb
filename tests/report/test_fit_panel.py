"""The fit QA panel (``qa_fit.png``): the fitted mesh is ray-cast (embree), the overlay is a
depth test, and the picture is deterministic."""

import numpy as np
import pytest
import trimesh

from headprep.fit.qa import COLUMNS, SHOW_THROUGH, render_qa

SIZE = 128
TITLE_PX, LABEL_PX = 16, 16  # rows at the top / bottom of a panel where text is drawn


@pytest.fixture(scope="module")
def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=4)  # radius 1 (the "fitted FLAME")
    rng = np.random.default_rng(0)
    d = rng.standard_normal((40000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64), d


def _panels(img: np.ndarray, row: int) -> list[np.ndarray]:
    band = img[row * SIZE : (row + 1) * SIZE].astype(np.int64)
    return [band[:, c * SIZE : (c + 1) * SIZE] for c in range(len(COLUMNS))]


def _qa(sphere, radius: float, seed: int = 0) -> np.ndarray:
    V, F, d = sphere
    n = len(d)
    return render_qa(d * radius, d, np.zeros(n), np.ones(n, bool), V, F, size=SIZE,
                     rng=np.random.default_rng(seed))  # fmt: skip


def test_mesh_panel_is_the_ray_cast_silhouette(sphere):
    img = _qa(sphere, 1.0)
    assert img.shape == (2 * SIZE, 4 * SIZE, 3) and img.dtype == np.uint8
    # the box is 0.6 x the mesh's extent on each side: the unit sphere is a disc of radius
    # SIZE / 2.4 px about the panel centre
    k = np.arange(SIZE) + 0.5
    r = np.hypot(*np.meshgrid(k - SIZE / 2, k - SIZE / 2)) / (SIZE / 2.4)
    text_free = np.zeros((SIZE, SIZE), bool)
    text_free[TITLE_PX : SIZE - LABEL_PX] = True
    for row in (0, 1):
        flame = _panels(img, row)[1]
        white = (flame == 255).all(-1)
        assert not white[(r < 0.97) & text_free].any()  # every pixel inside is hit ...
        assert white[(r > 1.03) & text_free].all()  # ... and none outside
        hit = ~white & text_free
        assert (flame[hit][:, 2] > flame[hit][:, 0]).all()  # shaded blue


@pytest.mark.parametrize(("radius", "scan_in_front"), [(1.05, True), (0.95, False)])
def test_overlay_is_a_depth_test(sphere, radius, scan_in_front):
    """Scan points just outside (inside) the mesh: the scan (mesh) wins the overlay, the
    other surface shows through by SHOW_THROUGH."""
    scan, flame, overlay, _ = _panels(_qa(sphere, radius), 0)
    c = slice(SIZE // 2 - 8, SIZE // 2 + 8)  # centre patch: both surfaces cover it
    near, far = (scan, flame) if scan_in_front else (flame, scan)
    want = (1 - SHOW_THROUGH) * near[c, c] + SHOW_THROUGH * far[c, c]
    np.testing.assert_allclose(overlay[c, c], want, rtol=0, atol=1.0)


def test_fit_panel_is_deterministic(sphere):
    a, b = _qa(sphere, 1.0, seed=1), _qa(sphere, 1.0, seed=2)
    assert a.tobytes() == b.tobytes()  # the rng argument no longer matters
