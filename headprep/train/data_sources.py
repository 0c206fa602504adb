"""Where stage-1 scans come from: the stage cache (``sample`` / ``fit-flame`` /
``skin-targets`` Outputs) or the synthetic generator; plus the config-driven entry point.

Cache adapter: for each manifest row of the chosen splits, the sample Output gives the
occupancy points (face, rest, then uniform rows; labels from the winding number) and the
surface samples, the fit-flame Output the named FLAME parameters (identity / expression
padded or cut to 100 / 50), the skin-targets Output the nearest fitted-FLAME surface point
of every occupancy point. Artifacts load lazily, one scan at a time. The dataset key hashes
the scan ids with their stage keys. Errors: E711 an upstream output is inconsistent with the
FLAME model; E201 (from the cache) an output is missing.
"""

import logging
from functools import partial
from pathlib import Path

import numpy as np

from headprep.cache import Cache
from headprep.errors import ContractError
from headprep.flame.model import FlameModel
from headprep.geometry.frames import flame_to_train
from headprep.pipeline.config import load_config
from headprep.pipeline.outputs import config_keys, load_outputs, outputs_key, require_outputs
from headprep.pipeline.runner import select_rows
from headprep.scan.manifest import read_manifest
from headprep.train.dataset import ScanTrainData, Stage1Dataset
from headprep.train.run_config import Stage1RunConfig

log = logging.getLogger("headprep")
FRAME_ATOL = 1e-9  # T_flame_to_train of the sample stage must be this model's


def _fit_params(fit) -> dict[str, np.ndarray]:
    def sized(a, n):
        a = np.asarray(a, dtype=np.float64).reshape(-1)[:n]
        return np.pad(a, (0, n - a.size))

    out = {"betas": sized(fit.betas, 100), "expression": sized(fit.expression, 50)}
    for k in ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose", "transl"):
        out[k] = np.asarray(getattr(fit, k), dtype=np.float64).reshape(3)
    return out


def scan_from_outputs(
    scan_id: str, sample, fit, skin, flame: FlameModel, source_key: str = "", with_views: bool = False
) -> ScanTrainData:
    """One :class:`ScanTrainData` from loaded sample / fit-flame / skin-targets Outputs (skin may be None).

    ``with_views`` also keeps the sample stage's training views (stage 2).
    """
    if not np.allclose(sample.T_flame_to_train, flame_to_train(flame.v_template), rtol=0, atol=FRAME_ATOL):
        raise ContractError(
            f"scan {scan_id!r}: the sample stage's training frame is not FLAME model {flame.name!r}'s",
            "use the same flame settings as 'headprep sample'",
            code="E711",
        )
    n = len(sample.occ_points)
    nn = {}
    if skin is not None:
        if skin.n_flame_faces != len(flame.faces) or len(skin.occ_face_ids) != n:
            raise ContractError(
                f"scan {scan_id!r}: skin targets do not match the sample points / FLAME model {flame.name!r}",
                "re-run 'headprep skin-targets'",
                code="E711",
            )
        nn = {
            "nn_face": np.asarray(skin.occ_face_ids, np.int64),
            "nn_bary": np.asarray(skin.occ_bary, np.float32),
            "nn_dist": np.asarray(skin.occ_dist, np.float32),
        }
    return ScanTrainData(
        scan_id=scan_id,
        occ_points=np.asarray(sample.occ_points, np.float32),
        occ_labels=np.asarray(sample.occ_labels, np.float32),
        occ_uniform=np.arange(n) >= int(sample.n_near_face) + int(sample.n_near_rest),
        surface_points=np.asarray(sample.surf_points, np.float32),
        surface_normals=np.asarray(sample.surf_normals, np.float32),
        surface_colors=np.asarray(sample.surf_colors, np.float32),
        flame=_fit_params(fit),
        source_key=source_key,
        **nn,
        **(_views(sample) if with_views else {}),
    )


def _views(sample) -> dict:
    return {
        "view_rgb": np.asarray(sample.view_rgb, np.uint8),
        "view_normal": np.asarray(sample.view_normal, np.uint8),
        "view_mask": np.asarray(sample.view_mask, bool),
        "view_global_orient": np.asarray(sample.view_global_orient, np.float64),
        "view_extent": float(sample.view_extent),
    }


def _load_scan(
    scan_id: str, entries: dict, flame: FlameModel, source_key: str, with_views: bool = False
) -> ScanTrainData:
    outs = load_outputs(entries)
    return scan_from_outputs(
        scan_id, outs["sample"], outs["fit-flame"], outs.get("skin-targets"), flame, source_key, with_views
    )


def cache_dataset(
    cfg: Stage1RunConfig, flame: FlameModel, with_nn: bool, with_views: bool = False
) -> Stage1Dataset:
    """A lazy :class:`Stage1Dataset` over the cached stage outputs of the manifest's scans."""
    d = cfg.data
    manifest = read_manifest(d.manifest, d.root or None)
    rows = select_rows(manifest, splits=tuple(d.splits))
    cache = Cache(d.cache_dir)
    stages = ["sample", "fit-flame"] + (["skin-targets"] if with_nn else [])
    pipeline = load_config(d.pipeline) if d.pipeline else None
    if pipeline is None:
        log.warning("training on each scan's most recent cached outputs (set data.pipeline for exact keys)")
    sources, ids, keys = [], [], []
    for row in rows:
        want = config_keys(row, stages, pipeline, manifest.root) if pipeline is not None else None
        entries = require_outputs(cache, row.scan_id, stages, want)
        key = outputs_key(entries)
        sources.append(partial(_load_scan, row.scan_id, entries, flame, key, with_views))
        ids.append(row.scan_id)
        keys.append(key)
    tc = cfg.train
    return Stage1Dataset(
        sources,
        ids,
        tc.points_near,
        tc.points_uniform,
        with_nn=with_nn,
        source_keys=keys,
        max_cached=d.max_cached_scans,
    )


def build_dataset(cfg: Stage1RunConfig, flame: FlameModel) -> Stage1Dataset:
    """The dataset a run config asks for (precomputed FLAME targets only when the run uses them;
    training views for stage 2)."""
    stage2 = cfg.train.stage == 2
    with_nn = cfg.train.flame_targets != "live" and not stage2
    if cfg.data.source == "synthetic":
        from headprep.train.synthetic import synthetic_scans

        d = cfg.data
        same = d.model_dump(
            include={"seed", "n_near", "n_uniform", "hair", "pose_scale", "n_surface", "view_size"}
        )
        scans = synthetic_scans(flame, d.n_scans, with_nn=with_nn, n_views=d.n_views if stage2 else 0, **same)
        return Stage1Dataset.from_scans(scans, cfg.train.points_near, cfg.train.points_uniform, with_nn)
    return cache_dataset(cfg, flame, with_nn, with_views=stage2)


def run_from_config(cfg: Stage1RunConfig, resume: str | Path | None = None):
    """Resolve the FLAME model and the data of ``cfg`` and train (what ``headprep train`` calls).

    ``train.stage = 2`` runs :func:`headprep.train.stage2.train_stage2` with ``resume`` as
    the stage-1 checkpoint to start from (or a stage-2 checkpoint to resume).
    """
    from headprep.flame.source import get_flame

    flame = get_flame(cfg.flame)
    if cfg.train.stage == 2:
        from headprep.train.stage2 import train_stage2

        return train_stage2(cfg, build_dataset(cfg, flame), flame, checkpoint=resume)
    from headprep.train.stage1 import train_stage1

    return train_stage1(cfg, build_dataset(cfg, flame), flame, resume=resume)
