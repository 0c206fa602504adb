"""``headprep fit-scan``: the three codes of a trained model fitted to an unseen scan (paper eq. 11).

Input: the scan's cached ``sample`` and ``fit-flame`` outputs, read by the training-data
adapter (:func:`headprep.train.data_sources.scan_from_outputs`), so the scan is in the
training frame with its fitted FLAME parameters. Loss, with the networks frozen:

``L = l_occ BCE(posed occupancy) + l_color sum_c (c - c*)^2 + l_normal (1 - n . n*)
+ l_shape mean(z_shape^2) + l_detail mean(z_detail^2) + l_color_reg mean(z_color^2)``

over fixed random subsets of the scan's occupancy points (near-surface and uniform) and
surface samples (colours mapped to [-1, 1]). The deformer does not depend on the codes,
so the Broyden inverse of every point runs once, before the optimisation; each step then
evaluates G at the K candidates of each point with the current shape code and takes the
max-logit converged one (as training does). Codes start at the training tables' means;
Adam. A stage-1 checkpoint fits z_shape alone (occupancy + prior).

Output ``OUT/<scan_id>/``: ``avatar.npz`` (codes + the scan's betas), ``canonical.ply``,
``posed.ply`` (the canonical mesh skinned to the scan's fitted pose, transl included: it
overlays the scan's sample points, same training frame), ``recon.npz`` (``points`` /
``colors``: area-uniform samples of ``posed.ply``, what ``headprep evaluate --recon OUT``
reads), ``posed_front.png`` and ``fit.json`` (settings, loss history, occupancy IoU on
the fit points at the start and the end).

Errors: E719 the scan's cached outputs are missing or do not fit the model; E201 (cache).
"""

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from headprep.artifacts import save_npz, write_json
from headprep.errors import CacheError, HeadprepError, StageError
from headprep.flame.model import FlameParams
from headprep.imaging.qa import write_png
from headprep.infer.avatars import Avatar, LoadedModel, code_tables
from headprep.infer.meshes import FRAME, canonical_avatar, pose_avatar, render_views, write_ply
from headprep.model.config import MeshConfig
from headprep.model.ganhead import gather_candidates, select_candidates
from headprep.model.ganhead_full import GANHeadFull
from headprep.train.dataset import ScanTrainData

log = logging.getLogger("headprep")


@dataclass(frozen=True)
class FitSettings:
    """Fit-scan settings (defaults: a few hundred Adam steps on a few thousand points)."""

    steps: int = 300
    lr: float = 0.02
    points_near: int = 4000
    points_uniform: int = 1000
    surface_points: int = 2000
    lambda_occ: float = 1.0
    lambda_color: float = 1.0
    lambda_normal: float = 1.0
    lambda_shape: float = 1e-3
    lambda_detail: float = 1e-3
    lambda_color_reg: float = 1e-3
    seed: int = 0
    mesh: MeshConfig = field(default_factory=MeshConfig)


@dataclass
class _Candidates:
    x_c: torch.Tensor  # (1, N, K, 3) canonical candidates
    x_n: torch.Tensor  # (1, N, K, 3) their shape-neutral points
    valid: torch.Tensor  # (1, N, K) converged


def _params(scan: ScanTrainData, device) -> FlameParams:
    p = FlameParams.from_numpy({k: np.array(v)[None] for k, v in scan.flame.items()}, dtype=torch.float32)
    return FlameParams(**{k: v.to(device) for k, v in vars(p).items()})


@torch.no_grad()
def _candidates(model: GANHeadFull, points: np.ndarray, cond, chunk: int = 8192) -> _Candidates:
    dev = model.z_detail.weight.device
    x = torch.tensor(np.asarray(points), dtype=torch.float32, device=dev)[None]
    parts = [model.coarse.deformer.inverse(x[:, s : s + chunk], cond) for s in range(0, x.shape[1], chunk)]
    x_c = torch.cat([p.x_c for p in parts], 1)
    x_n = model.coarse.deformer.shape_removal(x_c, cond.betas[:, None, None])
    return _Candidates(x_c, x_n, torch.cat([p.valid for p in parts], 1))


def _choose(model: GANHeadFull, c: _Candidates, vol: torch.Tensor):
    """Max-logit converged candidate: logits (1, N) (graph to the code), x_c, x_n, features, valid."""
    B, N, K, _ = c.x_n.shape
    logits, feat = model.coarse.neutral_logits(c.x_n.reshape(B, N * K, 3), vol)
    logits = logits.reshape(B, N, K)
    idx, any_valid = select_candidates(logits.detach(), c.valid)
    chosen = gather_candidates(logits, idx).masked_fill(~any_valid, -1000.0)
    f_s = gather_candidates(feat.reshape(B, N, K, -1), idx)
    return chosen, gather_candidates(c.x_c, idx), gather_candidates(c.x_n, idx), f_s, any_valid


def occupancy_iou(logits: torch.Tensor, labels: torch.Tensor) -> float:
    pred, gt = logits > 0, labels > 0.5
    return float((pred & gt).sum()) / max(float((pred | gt).sum()), 1.0)


def fit_codes(lm: LoadedModel, scan: ScanTrainData, s: FitSettings) -> tuple[Avatar, dict]:
    """Fitted avatar of ``scan`` and the fit's record (losses every 10 steps, IoU before / after)."""
    model, dev = lm.model, lm.device
    rng = np.random.default_rng(s.seed)
    near, uni = np.flatnonzero(~scan.occ_uniform), np.flatnonzero(scan.occ_uniform)
    pick = np.concatenate([
        rng.choice(near, min(s.points_near, len(near)), replace=False) if len(near) else near,
        rng.choice(uni, min(s.points_uniform, len(uni)), replace=False) if len(uni) else uni,
    ])  # fmt: skip
    surf = rng.choice(
        len(scan.surface_points), min(s.surface_points, len(scan.surface_points)), replace=False
    )
    p = _params(scan, dev)
    cond = model.coarse.flame6.skin_cond(p)
    occ = _candidates(model, scan.occ_points[pick], cond)
    labels = torch.tensor(scan.occ_labels[pick], dtype=torch.float32, device=dev)[None]
    use_fine = lm.has_fine and len(surf) > 0
    if use_fine:
        sc = _candidates(model, scan.surface_points[surf], cond)
        n_gt = torch.tensor(scan.surface_normals[surf], dtype=torch.float32, device=dev)[None]
        c_gt = 2.0 * torch.tensor(scan.surface_colors[surf], dtype=torch.float32, device=dev)[None] - 1.0
        thetas = model.thetas(p)
    tabs = code_tables(lm)
    codes = {
        k: torch.nn.Parameter(torch.as_tensor(tabs[k].mean(0), device=dev)[None])
        for k in ("z_shape", "z_detail", "z_color")
    }
    trainable = [codes["z_shape"]] + ([codes["z_detail"], codes["z_color"]] if use_fine else [])
    opt = torch.optim.Adam(trainable, lr=s.lr)
    history, iou0 = [], None
    t0 = time.perf_counter()
    for step in range(s.steps + 1):
        vol = model.coarse.occupancy.volume(codes["z_shape"])
        logits = _choose(model, occ, vol)[0]
        if iou0 is None:
            iou0 = occupancy_iou(logits.detach(), labels)
        if step == s.steps:
            break
        terms = {"occ": F.binary_cross_entropy_with_logits(logits, labels)}
        terms["reg_shape"] = codes["z_shape"].square().mean()
        if use_fine:
            _, x_c, x_n, f_s, ok = _choose(model, sc, vol)
            n_c, f_n = model.normal(x_n, codes["z_detail"], f_s)
            color = model.texture(x_n, codes["z_color"], thetas, f_s, f_n)
            n_p = model.posed_normals(n_c, x_c, cond)
            w = ok.float()
            terms["color"] = ((color - c_gt).square().sum(-1) * w).sum() / w.sum().clamp_min(1.0)
            terms["normal"] = ((1.0 - (n_p * n_gt).sum(-1)) * w).sum() / w.sum().clamp_min(1.0)
            terms["reg_detail"] = codes["z_detail"].square().mean()
            terms["reg_color"] = codes["z_color"].square().mean()
        weights = {
            "occ": s.lambda_occ,
            "reg_shape": s.lambda_shape,
            "color": s.lambda_color,
            "normal": s.lambda_normal,
            "reg_detail": s.lambda_detail,
            "reg_color": s.lambda_color_reg,
        }
        loss = sum(weights[k] * v for k, v in terms.items())
        if not torch.isfinite(loss):
            raise StageError(
                "E719", f"scan {scan.scan_id!r}: non-finite fit loss at step {step}", "lower --lr"
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 10 == 0 or step == s.steps - 1:
            history.append(
                {
                    "step": step,
                    "loss": float(loss.detach()),
                    **{k: float(v.detach()) for k, v in terms.items()},
                }
            )
    iou = occupancy_iou(logits.detach(), labels)
    av = Avatar(
        **{k: codes[k].detach()[0].cpu().numpy().astype(np.float32) for k in codes},
        betas=np.asarray(scan.flame["betas"], np.float32),
        name=scan.scan_id,
    )
    record = {
        "scan_id": scan.scan_id,
        "steps": s.steps,
        "lr": s.lr,
        "fitted": [k for k, v in codes.items() if any(v is t for t in trainable)],
        "iou_start": iou0,
        "iou_end": iou,
        "seconds": round(time.perf_counter() - t0, 3),
        "history": history,
    }
    return av, record


def load_scan(
    cache_dir: str | Path,
    scan_id: str,
    flame,
    pipeline: str | Path | None = None,
    manifest: str | Path | None = None,
    root: str | Path | None = None,
) -> ScanTrainData:
    """The scan's sample + fit-flame outputs as training data (exact keys given ``pipeline`` and ``manifest``;
    else the most recent outputs)."""
    from headprep.cache import Cache
    from headprep.pipeline.outputs import config_keys, load_outputs, outputs_key, require_outputs
    from headprep.train.data_sources import scan_from_outputs

    cache = Cache(cache_dir)
    stages = ("sample", "fit-flame")
    if pipeline is not None and manifest is not None:
        from headprep.pipeline.config import load_config
        from headprep.scan.manifest import read_manifest

        m = read_manifest(manifest, root)
        rows = [r for r in m.rows if r.scan_id == scan_id]
        if not rows:
            raise StageError("E719", f"scan {scan_id!r} is not in manifest {manifest}", "check --scan")
        entries = require_outputs(
            cache, scan_id, stages, config_keys(rows[0], stages, load_config(pipeline), m.root)
        )
    else:
        try:
            entries = require_outputs(cache, scan_id, stages)
        except CacheError as exc:
            raise StageError(
                "E719", exc.message, "run 'headprep run --until sample' on a manifest holding the scan"
            ) from exc
    try:
        outs = load_outputs(entries)
        return scan_from_outputs(
            scan_id, outs["sample"], outs["fit-flame"], None, flame, outputs_key(entries)
        )
    except HeadprepError as exc:
        raise StageError("E719", f"scan {scan_id!r}: {exc.message}", exc.hint) from exc


def scan_ids_of(
    scans: list[str], manifest: str | Path | None, split: str | None, root: str | Path | None = None
) -> list[str]:
    """The ``--scan`` ids plus, with ``split``, every scan of that manifest split (E902 if none)."""
    ids = list(scans)
    if split is not None:
        if manifest is None:
            raise StageError("E902", "--split needs --manifest", "e.g. --manifest manifest.csv --split test")
        from headprep.scan.manifest import read_manifest

        ids += [
            r.scan_id for r in read_manifest(manifest, root).rows if r.split == split and r.scan_id not in ids
        ]
    if not ids:
        raise StageError("E902", "no scan to fit", "pass --scan ID (repeatable) or --manifest M --split test")
    return ids


def recon_samples(mesh, n: int, seed: int) -> dict[str, np.ndarray]:
    """Area-uniform points (n, 3) and their interpolated vertex colours (n, 3) on a mesh."""
    from headprep.geometry.mesh_sampling import bary_points, sample_area

    if len(mesh.faces) == 0:
        return {"points": np.zeros((0, 3), np.float32), "colors": np.zeros((0, 3), np.float32)}
    fid, bary = sample_area(mesh.vertices, mesh.faces, n, np.random.default_rng(seed))
    colors = np.einsum("nk,nkd->nd", bary, mesh.colors[mesh.faces[fid]])
    pts = bary_points(mesh.vertices, mesh.faces, fid, bary)
    return {"points": pts.astype(np.float32), "colors": np.clip(colors, 0, 1).astype(np.float32)}


def fit_scan(
    lm: LoadedModel,
    scan: ScanTrainData,
    s: FitSettings,
    out: str | Path,
    size: int = 256,
    n_recon: int = 100_000,
) -> dict:
    """Fit, then write the avatar, meshes, picture and fit.json into ``out``; returns the record."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    av, record = fit_codes(lm, scan, s)
    mesh, canonical = canonical_avatar(lm, av, s.mesh)
    posed = pose_avatar(lm, av, mesh, scan.flame, keep_transl=True)
    av.save(out / "avatar.npz")
    write_ply(out / "canonical.ply", canonical)
    write_ply(out / "posed.ply", posed)
    save_npz(out / "recon.npz", recon_samples(posed, n_recon, s.seed))
    write_png(out / "posed_front.png", render_views(posed, np.zeros(1), size=size)[0])
    record |= {
        "checkpoint": str(lm.path),
        "checkpoint_sha256": lm.digest,
        "frame": FRAME,
        "posed_note": "posed.ply: the canonical mesh skinned to the scan's fitted FLAME pose (with transl)",
        "vertices": len(mesh.vertices),
    }
    write_json(out / "fit.json", record)
    return record
