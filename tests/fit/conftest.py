"""Fixtures of the fit tests: a small random FLAME-shaped model (unit tests of the
numerics) and, for the stage tests, the seeded stand-in model and demo scans."""

from dataclasses import dataclass

import numpy as np
import pytest

from headprep.flame.model import FLAME_PARENTS, FlameModel


def random_flame(seed: int = 0, n_vertices: int = 60, n_shape: int = 100, n_expr: int = 50) -> FlameModel:
    """A random FLAME-format model: 5 joints with FLAME parents, normalised regressor and
    weights, random bases (no head geometry; for Jacobian / relation tests)."""
    rng = np.random.default_rng(seed)
    V = n_vertices
    v = rng.normal(size=(V, 3)) * 0.08
    faces = np.stack([rng.choice(V, 3, replace=False) for _ in range(2 * V)]).astype(np.int64)
    J = rng.random((5, V))
    W = rng.random((V, 5)) ** 3
    return FlameModel(
        v_template=v,
        faces=faces,
        shapedirs=rng.normal(size=(V, 3, n_shape)) * 1e-3,
        exprdirs=rng.normal(size=(V, 3, n_expr)) * 1e-3,
        posedirs=rng.normal(size=(V, 3, 36)) * 1e-3,
        J_regressor=J / J.sum(1, keepdims=True),
        weights=W / W.sum(1, keepdims=True),
        parents=FLAME_PARENTS.copy(),
        lmk_faces=rng.choice(len(faces), 68),
        lmk_bary=(lambda b: b / b.sum(1, keepdims=True))(rng.random((68, 3))),
        masks={},
        name=f"random-{seed}",
    )


@pytest.fixture(scope="session")
def rand_flame():
    return random_flame(0)


# -- demo-scan fixtures of the stage tests -----------------------------------------------------
@dataclass(frozen=True)
class Landmarks:
    """The three fields fit-flame reads from the landmarks stage Output."""

    lmk3d: np.ndarray
    valid: np.ndarray
    spread: np.ndarray


def noisy_landmarks(gt: np.ndarray, seed: int, noise_mm: float = 2.0, moved_mm: float = 40.0) -> Landmarks:
    """Truth + noise; a third of the inner 51 invalid and moved away; contour left valid."""
    rng = np.random.default_rng(seed)
    lmk = gt + rng.normal(size=gt.shape) * noise_mm
    valid = np.ones(68, dtype=bool)
    bad = 17 + rng.choice(51, size=17, replace=False)
    valid[bad] = False
    d = rng.normal(size=(17, 3))
    lmk[bad] += moved_mm * d / np.linalg.norm(d, axis=1, keepdims=True)
    return Landmarks(lmk, valid, np.full(68, 0.5))


def run_fit(scan, lm, flame, cfg=None, seed: int = 0):
    from headprep.stages import fit_flame as ff

    return ff.run(cfg or ff.Config(), {"landmarks": lm}, scan, rng=np.random.default_rng(seed), flame=flame)


def face_errors(out, true_vertices: np.ndarray, flame) -> np.ndarray:
    """Per-vertex distance (scan units) of the fit to the true FLAME mesh on the face region."""
    face = flame.masks["face"]
    return np.linalg.norm(out.vertices_in_scan()[face] - true_vertices[face], axis=1)


@pytest.fixture(scope="session")
def standin():
    from headprep.flame.standin import make_standin

    return make_standin(0)


@pytest.fixture(scope="session")
def demo(demo_data):
    """[(scan, ground truth)] of the session's demo scans (millimetres)."""
    from headprep.artifacts import load_npz
    from headprep.scan.load import read_scan

    out = []
    for gt_path in sorted((demo_data / "ground_truth").glob("*.npz")):
        sid = gt_path.stem
        scan = read_scan(
            demo_data / "scans" / sid / f"{sid}.obj", scan_id=sid, unit="mm", up="+y", forward="+z"
        )
        out.append((scan, load_npz(gt_path)))
    return out


@pytest.fixture(scope="session")
def fits(demo, standin):
    """One default fit per demo scan with noisy, partly invalid landmarks (seed = scan index)."""
    return [
        run_fit(scan, noisy_landmarks(gt["landmarks3d"], i), standin) for i, (scan, gt) in enumerate(demo)
    ]
