"""The seeded FLAME-format stand-in model (for tests and the demo; no licensed files needed).

``make_standin(seed)`` returns a :class:`~headprep.flame.model.FlameModel` with FLAME's
joints and parents, 300 identity and 100 expression components, 36 pose correctives, an
iBUG-68 landmark embedding and FLAME-named region masks, on a head-like template in the
FLAME frame (metres, +y up, face along +z, +x the subject's left):

- template (:mod:`~headprep.flame.standin_template`, the same for every seed): about 5.2k
  vertices; cranium, face, jaw, chin, nose, brows, lips, cheeks, ears and a neck whose cut
  at the bottom is an open boundary; a mouth slit (an opening whose lips part when the jaw
  opens); two eyeball spheres, each its own connected component;
- rig (:mod:`~headprep.flame.standin_rig`): joints 0 root (in the lower neck), 1 neck,
  2 jaw (below the ears, behind the mouth), 3 left eye, 4 right eye (eyeball centres), with
  parents [-1, 0, 1, 1, 1]; smooth LBS weights; landmarks at their anatomical places;
- bases (:mod:`~headprep.flame.standin_bases`): drawn from ``seed``.

Measured (the template is the same for every seed): 5244 vertices, 10368 faces; outer eye
corners (iBUG 36-45) 91.5 mm apart, mouth corners 58 mm, nasion-chin 113 mm, jaw line
(0-16) 137 mm; bounding box x +-87 mm, y -190..130 mm, z -149..79 mm (FLAME 2020:
x +-108, y -190..132, z -155..76; eyes 91.5 mm apart).
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import numpy as np

from headprep.flame.model import FLAME_PARENTS, FlameModel
from headprep.flame.standin_bases import expression_basis, identity_basis, pose_correctives
from headprep.flame.standin_rig import joint_regressor, landmark_embedding, lbs_weights, region_masks
from headprep.flame.standin_template import CENTRE, build_template

MM = 1e-3
UV_AXIS_Z = CENTRE[2] * MM  # the cylinder axis of the UV projection: x = 0, z = UV_AXIS_Z (m)
UV_Y_RANGE = (-0.195, 0.135)  # heights (m) mapped to v = 0 and v = 1

LOG = logging.getLogger("headprep")
_CACHE: dict[int, dict[str, object]] = {}


def _build_arrays(seed: int) -> dict[str, object]:
    t = build_template()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    weights = lbs_weights(t)
    lmk_faces, lmk_bary = landmark_embedding(t)
    return {
        "v_template": t.vertices * MM,
        "faces": t.faces.astype(np.int64),
        "shapedirs": identity_basis(t, rng),
        "exprdirs": expression_basis(t, weights[:, 2], rng),
        "posedirs": pose_correctives(t, weights, rng),
        "J_regressor": joint_regressor(t),
        "weights": weights,
        "parents": FLAME_PARENTS.copy(),
        "lmk_faces": lmk_faces,
        "lmk_bary": lmk_bary,
        "masks": region_masks(t),
    }


def _code_hash() -> str:
    """sha256 of the stand-in's source files: the disk memo is only valid for this code."""
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in ("standin.py", "standin_bases.py", "standin_rig.py", "standin_template.py"):
        h.update((here / name).read_bytes())
    h.update(np.__version__.encode())
    return h.hexdigest()[:16]


def _memo_dir() -> Path | None:
    """``$HEADPREP_STANDIN_CACHE``, else ``$XDG_CACHE_HOME/headprep`` (``~/.cache/headprep``);
    ``HEADPREP_STANDIN_CACHE=off`` builds every time."""
    env = os.environ.get("HEADPREP_STANDIN_CACHE")
    if env == "off":
        return None
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "headprep"


def _disk_memo(seed: int) -> dict[str, object]:
    """The arrays of :func:`_build_arrays`, memoised on disk (building takes ~1.5-3 s and
    every worker process of a run would pay it). The file name carries the seed and the hash
    of the stand-in's code; it is written to a temporary name and renamed, so concurrent
    workers never read a partial file. Any problem reading or writing it: build in memory."""
    d = _memo_dir()
    path = d / f"standin-seed{seed}-{_code_hash()}.npz" if d is not None else None
    if path is not None and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                flat = {k: z[k] for k in z.files}
            masks = {k[5:]: v for k, v in flat.items() if k.startswith("mask:")}
            return {**{k: v for k, v in flat.items() if not k.startswith("mask:")}, "masks": masks}
        except (OSError, ValueError, KeyError):
            LOG.debug("stand-in memo %s unreadable: rebuilding", path)
    a = _build_arrays(seed)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            flat = {k: v for k, v in a.items() if isinstance(v, np.ndarray)}
            flat |= {f"mask:{k}": v for k, v in a["masks"].items()}
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            with open(tmp, "wb") as fh:
                np.savez(fh, **flat)
            os.replace(tmp, path)
        except OSError:
            LOG.debug("stand-in memo %s not writable", path)
    return a


def make_standin(seed: int = 0) -> FlameModel:
    """The stand-in FLAME model for ``seed`` (deterministic; memoised per seed).

    Each call returns fresh copies of the arrays, so callers may modify them freely.

    Args:
        seed: selects the identity, expression and pose-corrective bases; the template,
            rig and landmarks are the same for every seed.

    Returns:
        A :class:`FlameModel` named ``"standin-seed<seed>"``.
    """
    seed = int(seed)
    if seed not in _CACHE:
        _CACHE[seed] = _disk_memo(seed)
    a = _CACHE[seed]
    arrays = {k: np.array(v, copy=True) for k, v in a.items() if isinstance(v, np.ndarray)}
    masks = {k: v.copy() for k, v in a["masks"].items()}
    return FlameModel(**arrays, masks=masks, name=f"standin-seed{seed}")


def standin_uv(model: FlameModel) -> np.ndarray:
    """(V, 2) texture coordinates of the template: a frontal cylindrical projection.

    u = 0.5 + atan2(x, z - UV_AXIS_Z) / (2 pi) (the face at u = 0.5, the seam at the back of
    the head), v = (y - UV_Y_RANGE[0]) / (UV_Y_RANGE[1] - UV_Y_RANGE[0]) (v up), both in [0, 1].
    """
    return cylindrical_uv(model.v_template)


def cylindrical_uv(vertices: np.ndarray) -> np.ndarray:
    """Frontal cylindrical UVs of FLAME-frame points (metres), see :func:`standin_uv`."""
    v = np.asarray(vertices, dtype=np.float64)
    u = 0.5 + np.arctan2(v[:, 0], v[:, 2] - UV_AXIS_Z) / (2.0 * np.pi)
    vv = (v[:, 1] - UV_Y_RANGE[0]) / (UV_Y_RANGE[1] - UV_Y_RANGE[0])
    return np.clip(np.stack([u, vv], axis=1), 0.0, 1.0)
