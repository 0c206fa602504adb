"""Fixtures for the FLAME-core tests: random FLAME-shaped models and small FLAME-format files."""

import inspect
import pickle
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from headprep.flame.model import FLAME_PARENTS, FlameModel


def random_flame_arrays(seed: int, V: int, F: int) -> dict:
    """Raw FLAME-file-like arrays (shapedirs with all 400 columns) with FLAME's structure."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-0.1, 0.1, (V, 3)) * np.array([1.0, 1.5, 1.1])  # ~0.3 m tall, metres
    jreg = np.zeros((5, V))
    for j in range(5):  # each joint regressed from a few vertices (sparse, like the real file)
        ids = rng.choice(V, size=min(40, V), replace=False)
        w = rng.uniform(0.1, 1.0, ids.size)
        jreg[j, ids] = w / w.sum()
    return {
        "v_template": v,
        "f": rng.integers(0, V, (F, 3)).astype(np.uint32),
        "shapedirs": rng.normal(0.0, 1e-3, (V, 3, 400)),
        "posedirs": rng.normal(0.0, 1e-3, (V, 3, 36)),
        "J_regressor": jreg,
        "weights": rng.dirichlet(np.full(5, 0.5), V),
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        "lmk_face_idx": rng.integers(0, F, 68).astype(np.uint32),
        "lmk_b_coords": rng.dirichlet(np.ones(3), 68),
        "masks": {"face": np.sort(rng.choice(V, V // 3, replace=False)), "scalp": np.arange(V // 10)},
    }


@pytest.fixture(scope="session")
def random_flame_arrays_source() -> str:
    """Source of :func:`random_flame_arrays` with its imports, for scripts run in subprocesses."""
    return "import pickle\nimport numpy as np\n\n" + inspect.getsource(random_flame_arrays)


@pytest.fixture(scope="session")
def make_random_flame():
    """Factory: a random FLAME-shaped FlameModel (default V = 5023, 9976 faces)."""

    def make(seed: int = 0, V: int = 5023, F: int = 9976) -> FlameModel:
        a = random_flame_arrays(seed, V, F)
        return FlameModel(
            v_template=a["v_template"],
            faces=a["f"].astype(np.int64),
            shapedirs=a["shapedirs"][:, :, :300],
            exprdirs=a["shapedirs"][:, :, 300:],
            posedirs=a["posedirs"],
            J_regressor=a["J_regressor"],
            weights=a["weights"],
            parents=FLAME_PARENTS.copy(),
            lmk_faces=a["lmk_face_idx"].astype(np.int64),
            lmk_bary=a["lmk_b_coords"],
            masks=a["masks"],
            name=f"random-seed{seed}",
        )

    return make


@pytest.fixture
def write_small_flame():
    """Factory writing a small FLAME-format folder (plain Python-3 pickles, V = 60).

    ``write(dir, model=..., embedding=..., masks=...)``: each keyword is a callable that may
    edit the raw dict before it is pickled (or return a replacement object).
    Returns the raw arrays.
    """

    def write(d: Path, seed: int = 1, model=None, embedding=None, masks=None) -> dict:
        d.mkdir(parents=True, exist_ok=True)
        a = random_flame_arrays(seed, V=60, F=100)
        m = {k: a[k] for k in ("v_template", "f", "shapedirs", "posedirs", "weights", "kintree_table")}
        m["J_regressor"] = sp.csc_matrix(a["J_regressor"])
        m.update(J=a["J_regressor"] @ a["v_template"], bs_style="lbs", bs_type="lrotmin")
        e = {"lmk_face_idx": a["lmk_face_idx"], "lmk_b_coords": a["lmk_b_coords"]}
        k = dict(a["masks"])
        for obj, edit, name in (
            (m, model, "generic_model.pkl"),
            (e, embedding, "flame_static_embedding_68.pkl"),
            (k, masks, "FLAME_masks.pkl"),
        ):
            if edit is not None:
                out = edit(obj)
                obj = obj if out is None else out
            (d / name).write_bytes(pickle.dumps(obj, protocol=4))
        return a

    return write
