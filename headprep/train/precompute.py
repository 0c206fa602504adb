"""Precompute: the canonical point seen by every pixel of every training view (stage 2 input).

Per scan (reference/ganhead.md §2.9, our own implementation):

1. **Canonical mesh** of the scan's shape code and identity by marching cubes on a
   multi-resolution occupancy grid (:func:`headprep.model.canonical_mesh.extract_canonical`).
2. Per view k: **skin it forward** to the view's pose (the scan's FLAME parameters with the
   global orientation ``view_global_orient[k]``, which is what the sample stage's yaw turn
   about the root joint is) with the stage-1 deformer.
3. **Cast** one orthographic ray per pixel, exactly the sample stage's camera
   (:mod:`headprep.imaging.ortho`: pixel (i, j) looks along -z through
   ``x = e (-1 + (2 j + 1) / S)``, ``y = e (1 - (2 i + 1) / S)``), onto the posed mesh
   with embree (:class:`headprep.geometry.raycast.MeshRaycaster`, float64 hit points).
4. **Root-find** every hit: Broyden on ``forward(x) - x_d`` started at the hit's
   barycentric canonical point (the deformer's inverse on the branch the mesh was
   rendered from; roots that jump farther than ``max_jump`` or do not converge are dropped).

The result is sparse: flat pixel ids ``k S^2 + i S + j`` and canonical points x_c
(training frame, canonical pose, the scan's identity). It is cached per scan and per model
under ``<dir>/<scan_id>/<key16>/`` (``correspondences.npz`` + ``meta.json``, written to a
temporary folder and renamed); the key hashes the stage-1 weights
(:func:`headprep.model.ganhead_full.coarse_state_hash`), the scan's data key (its source
key, FLAME parameters and view poses), the settings and :data:`PRECOMPUTE_VERSION`.

Errors: E716 the canonical mesh of a scan is empty (the stage-1 model is untrained or the
code is out of range) or a cached artifact is unreadable.
"""

import hashlib
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from headprep.artifacts import canonical_json, load_npz, read_json, save_npz, write_json
from headprep.errors import StageError
from headprep.flame.model import FlameParams
from headprep.geometry.raycast import MeshRaycaster
from headprep.imaging.ortho import pixel_centres
from headprep.model.broyden import BroydenResult, broyden
from headprep.model.canonical_mesh import extract_canonical
from headprep.model.deformer import ForwardDeformer, blend
from headprep.model.flame6 import SkinCond
from headprep.model.ganhead import GANHead
from headprep.model.ganhead_full import with_orient
from headprep.train.dataset import ScanTrainData
from headprep.train.stage2_config import PrecomputeConfig

log = logging.getLogger("headprep")
PRECOMPUTE_VERSION = 1


@dataclass(frozen=True)
class Correspondences:
    """Canonical points of the training views' pixels (one scan).

    Attributes:
        pixel_index: (H,) int64 flat pixel ids ``k S^2 + row S + col``, sorted.
        canonical: (H, 3) float32 canonical points x_c (training frame).
        n_views: K views; size: S pixels; extent: half-width of the window.
        n_hit: pixels whose ray hit the posed canonical mesh (before root finding).
        n_faces: faces of the canonical mesh.
    """

    pixel_index: np.ndarray
    canonical: np.ndarray
    n_views: int
    size: int
    extent: float
    n_hit: int
    n_faces: int

    def view(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel ids within view k (H_k,) and their canonical points (H_k, 3)."""
        s2 = self.size * self.size
        lo, hi = np.searchsorted(self.pixel_index, [k * s2, (k + 1) * s2])
        return self.pixel_index[lo:hi] - k * s2, self.canonical[lo:hi]

    def dense(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """View k as images: canonical points (S, S, 3) (0 elsewhere) and the mask (S, S)."""
        pix, pts = self.view(k)
        img = np.zeros((self.size * self.size, 3), dtype=np.float32)
        mask = np.zeros(self.size * self.size, dtype=bool)
        img[pix], mask[pix] = pts, True
        return img.reshape(self.size, self.size, 3), mask.reshape(self.size, self.size)

    def save(self, dir: Path) -> None:
        save_npz(
            Path(dir) / "correspondences.npz", {"pixel_index": self.pixel_index, "canonical": self.canonical}
        )

    @classmethod
    def load(cls, dir: Path, meta: dict) -> "Correspondences":
        a = load_npz(Path(dir) / "correspondences.npz")
        return cls(
            pixel_index=np.asarray(a["pixel_index"]),
            canonical=np.asarray(a["canonical"]),
            **{k: meta[k] for k in ("n_views", "size", "extent", "n_hit", "n_faces")},
        )


def scan_data_key(scan: ScanTrainData) -> str:
    """What the correspondences of a scan depend on besides the model: data key, params, views."""
    h = hashlib.sha256(scan.source_key.encode())
    for k in sorted(scan.flame):
        h.update(k.encode() + np.ascontiguousarray(scan.flame[k], np.float64).tobytes())
    h.update(np.ascontiguousarray(scan.view_global_orient, np.float64).tobytes())
    h.update(f"{scan.view_rgb.shape}:{scan.view_extent}".encode())
    return h.hexdigest()


def precompute_key(model_hash: str, scan: ScanTrainData, cfg: PrecomputeConfig) -> str:
    """Cache key of one scan's correspondences."""
    payload = {
        "version": PRECOMPUTE_VERSION,
        "model": model_hash,
        "scan": scan_data_key(scan),
        "config": cfg.semantic_dict(),
    }
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def root_find_from(
    deformer: ForwardDeformer, x_d: Tensor, x0: Tensor, cond: SkinCond, max_steps: int
) -> BroydenResult:
    """Broyden roots of ``forward_skin(x) = x_d`` (M, 3) of scan 0 of ``cond`` from starts x0 (M, 3)."""
    bidx = torch.zeros(len(x0), dtype=torch.long, device=x0.device)
    _, w, _, _ = deformer.query(x0, cond.betas[bidx])
    J0 = blend(w, cond.A, bidx)[:, :, :3] @ torch.linalg.inv(blend(w, cond.A_cano, bidx)[:, :, :3])
    c = deformer.cfg
    return broyden(
        lambda x, ids: deformer.forward_skin(x, cond, bidx[ids]) - x_d[ids],
        x0,
        torch.linalg.inv(J0),
        max_steps=max_steps,
        cvg_tol=c.cvg_tol,
        dvg_tol=c.dvg_tol,
        eps=c.eps,
    )


def ortho_rays(size: int, extent: float, lo: np.ndarray, hi: np.ndarray, z_start: float):
    """Pixels inside the (x, y) box [lo, hi] (one pixel margin): flat ids, origins (n, 3), direction."""
    xs, ys = pixel_centres(size, extent)
    pixel = 2.0 * extent / size
    cols = np.flatnonzero((xs >= lo[0] - pixel) & (xs <= hi[0] + pixel))
    rows = np.flatnonzero((ys >= lo[1] - pixel) & (ys <= hi[1] + pixel))
    rr, cc = (a.ravel() for a in np.meshgrid(rows, cols, indexing="ij"))
    origins = np.stack([xs[cc], ys[rr], np.full(len(rr), z_start)], axis=1)
    return rr * size + cc, origins, np.array([0.0, 0.0, -1.0])


def skin_vertices(deformer: ForwardDeformer, verts: Tensor, cond: SkinCond, chunk: int) -> Tensor:
    """Canonical vertices (V, 3) of scan 0 of ``cond`` -> posed (V, 3), in chunks."""
    bidx = torch.zeros(len(verts), dtype=torch.long, device=verts.device)
    out = [
        deformer.forward_skin(verts[s : s + chunk], cond, bidx[s : s + chunk])
        for s in range(0, len(verts), chunk)
    ]
    return torch.cat(out) if out else verts


@torch.no_grad()
def compute_correspondences(
    model: GANHead, index: int, scan: ScanTrainData, cfg: PrecomputeConfig
) -> Correspondences:
    """Correspondences of scan ``scan`` (code row ``index``) under the stage-1 ``model`` (eval)."""
    if not scan.has_views:
        raise StageError("E716", f"scan {scan.scan_id!r} has no training views", "run 'headprep sample'")
    device = model.z_shape.weight.device
    dtype = model.flame6.dtype
    params = FlameParams.from_numpy({k: np.array(v)[None] for k, v in scan.flame.items()}, dtype=dtype)
    params = FlameParams(**{k: v.to(device) for k, v in vars(params).items()})
    mesh = extract_canonical(model, model.z_shape.weight[index : index + 1], params.betas, cfg.mesh)
    if len(mesh.faces) == 0:
        raise StageError(
            "E716",
            f"scan {scan.scan_id!r}: the stage-1 model's canonical mesh is empty",
            "train stage 1 longer (or check the checkpoint) before stage 2",
        )
    K, S = len(scan.view_global_orient), scan.view_rgb.shape[1]
    verts_c = torch.as_tensor(mesh.vertices, dtype=dtype, device=device)
    ids, pts, n_hit = [], [], 0
    for k in range(K):
        orient = torch.tensor(np.array(scan.view_global_orient[k]), dtype=dtype, device=device)[None]
        cond = model.flame6.skin_cond(with_orient(params, orient))
        posed = skin_vertices(model.deformer, verts_c, cond, cfg.chunk).double().cpu().numpy()
        lo, hi = posed.min(0), posed.max(0)
        pix, origins, direction = ortho_rays(S, scan.view_extent, lo, hi, hi[2] + 1.0)
        hits = MeshRaycaster(posed, mesh.faces).cast(origins, np.broadcast_to(direction, origins.shape))
        ok = hits.hit
        n_hit += int(ok.sum())
        pix, fid, bary, x_d = pix[ok], hits.face_id[ok], hits.bary[ok], hits.points[ok]
        x0 = np.einsum("nk,nkd->nd", bary, mesh.vertices[mesh.faces[fid]])
        for s in range(0, len(pix), cfg.chunk):
            xd_t = torch.as_tensor(x_d[s : s + cfg.chunk], dtype=dtype, device=device)
            x0_t = torch.as_tensor(x0[s : s + cfg.chunk], dtype=dtype, device=device)
            res = root_find_from(model.deformer, xd_t, x0_t, cond, cfg.max_steps)
            good = res.converged & ((res.x - x0_t).norm(dim=-1) < cfg.max_jump)
            good = good.cpu().numpy()
            ids.append(k * S * S + pix[s : s + cfg.chunk][good])
            pts.append(res.x.cpu().numpy()[good].astype(np.float32))
    pixel_index = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    canonical = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
    order = np.argsort(pixel_index, kind="stable")
    return Correspondences(
        pixel_index=pixel_index[order].astype(np.int64),
        canonical=canonical[order],
        n_views=K,
        size=S,
        extent=float(scan.view_extent),
        n_hit=n_hit,
        n_faces=len(mesh.faces),
    )


def cached_correspondences(
    model: GANHead,
    index: int,
    scan: ScanTrainData,
    cfg: PrecomputeConfig,
    cache_dir: Path,
    model_hash: str,
    compute: bool = True,
) -> Correspondences | None:
    """Load the scan's correspondences from ``cache_dir`` or compute and store them.

    Returns None when they are not cached and ``compute`` is False.
    """
    key = precompute_key(model_hash, scan, cfg)
    out = Path(cache_dir) / scan.scan_id / key[:16]
    if (out / "meta.json").is_file():
        try:
            meta = read_json(out / "meta.json")
            if meta.get("key") == key:
                return Correspondences.load(out, meta)
        except Exception as exc:  # a corrupt entry is recomputed below
            log.warning("precompute cache entry %s unreadable (%s); recomputing", out, exc)
    if not compute:
        return None
    t0 = time.perf_counter()
    corr = compute_correspondences(model, index, scan, cfg)
    meta = {
        "key": key,
        "scan_id": scan.scan_id,
        "model_hash": model_hash,
        "scan_data_key": scan_data_key(scan),
        "version": PRECOMPUTE_VERSION,
        "n_views": corr.n_views,
        "size": corr.size,
        "extent": corr.extent,
        "n_hit": corr.n_hit,
        "n_valid": len(corr.pixel_index),
        "n_faces": corr.n_faces,
        "seconds": round(time.perf_counter() - t0, 3),
        "frame": "training (FLAME6); canonical points x_c",
    }
    tmp = out.parent / f".{out.name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    corr.save(tmp)
    write_json(tmp / "meta.json", meta)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    log.debug(
        "precompute %s: %d / %d pixels valid (%.1fs)",
        scan.scan_id,
        meta["n_valid"],
        corr.n_hit,
        meta["seconds"],
    )
    return corr
