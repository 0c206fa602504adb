"""One scan through the fit: landmarks -> similarity -> staged LM -> errors, flags, QA.

:func:`fit_flame_to_scan` returns a :class:`~headprep.fit.result.FitResult`; the ``fit-flame``
stage (:mod:`headprep.stages.fit_flame`, which documents the steps and codes) stores it as its
Output.
"""

from __future__ import annotations

import logging
from dataclasses import fields, replace

import numpy as np
from scipy.spatial import cKDTree

from headprep.errors import StageError
from headprep.fit.align import Similarity, robust_similarity
from headprep.fit.correspond import (
    ScanCloud,
    build_regions,
    closest_on_mesh,
    gate_s2m,
    neck_plane,
    pairs_m2s,
    sample_scan,
    triangle_normals,
)
from headprep.fit.flame_jac import FlameJacobian
from headprep.fit.optimize import Diverged, Problem, SolverOptions, StagePlan, Weights, solve
from headprep.fit.qa import render_qa
from headprep.fit.result import FitErrors, FitResult
from headprep.flame.model import FlameParams
from headprep.geometry.frames import apply
from headprep.geometry.mesh_sampling import vertex_normals

LOG = logging.getLogger("headprep")
INNER = np.arange(17, 68)
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254}
STAGES = ("rigid", "landmarks", "shape", "full")  # solver passes (Config tuples follow this order)
QA_SAMPLES = 50000  # extra scan samples drawn for the QA picture only


def _choose_scale(cfg, s_est: float, scan) -> tuple[float, bool, str]:
    """(scale in scan units per metre, free in the fit?, where it came from).

    A free scale starts at (and, unless ``scale_mode = "estimate"``, is held near by
    ``w_scale``) the returned value: the face-based estimate of the landmarks stage when it
    found no common unit, else the mean-head alignment's ``s_est``."""
    found = getattr(scan, "unit_choice", None)
    if cfg.scale_mode == "estimate":
        return s_est, True, "estimated"
    if cfg.scale_mode == "declared":
        return 1.0 / scan.unit_to_m, False, "declared"
    if found is not None and found.source == "estimated":
        return 1.0 / scan.unit_to_m, True, "estimated"
    base = "snapped" if found is not None and found.source == "snapped" else "declared"
    tol = np.log1p(cfg.unit_tolerance)
    if abs(np.log(s_est * scan.unit_to_m)) <= tol:
        return 1.0 / scan.unit_to_m, False, base
    best = min(UNITS, key=lambda u: abs(np.log(s_est * UNITS[u])))
    if abs(np.log(s_est * UNITS[best])) <= tol:
        return 1.0 / UNITS[best], False, f"corrected:{best}"
    return s_est, True, "estimated"


def _align(
    cfg, sid: str, src: np.ndarray, lmk3d: np.ndarray, valid: np.ndarray, spread: np.ndarray, scan
) -> tuple[Similarity, np.ndarray, np.ndarray, str, bool]:
    """Similarity FLAME -> scan on the inner landmarks; returns (sim, used (68,), conf (68,),
    unit_source, scale free in the fit)."""
    use = valid.copy()
    use[:17] = False
    if use.sum() < cfg.min_landmarks:
        raise StageError(
            "E621",
            f"scan {sid!r}: only {int(use.sum())} valid inner landmarks "
            f"(fit-flame needs {cfg.min_landmarks})",
            "check the landmarks stage's QA images (is the face visible in the renders?)",
        )
    idx = np.flatnonzero(use)
    first = robust_similarity(src[idx], lmk3d[idx], trim=cfg.align_trim, max_iter=cfg.align_max_iter)
    spread_mm = np.nan_to_num(spread, nan=0.0) / first.s * 1000.0
    use &= spread_mm <= cfg.max_spread_mm
    idx = np.flatnonzero(use)
    if len(idx) < cfg.min_landmarks:
        raise StageError(
            "E621",
            f"scan {sid!r}: only {len(idx)} inner landmarks agree across views",
            "check the landmarks stage's QA images",
        )
    conf = 1.0 / (1.0 + (spread_mm / cfg.spread_mm) ** 2)
    est = robust_similarity(src[idx], lmk3d[idx], conf[idx], trim=cfg.align_trim, max_iter=cfg.align_max_iter)
    s_start, free, source = _choose_scale(cfg, est.s, scan)
    sim = (
        est
        if s_start == est.s
        else robust_similarity(
            src[idx], lmk3d[idx], conf[idx], scale=s_start, trim=cfg.align_trim, max_iter=cfg.align_max_iter
        )
    )
    rms_mm = sim.rms / sim.s * 1000.0
    n_in = int(sim.inliers.sum())
    if rms_mm > cfg.max_align_rms_mm or n_in < max(cfg.min_landmarks // 2, 6):
        raise StageError(
            "E622",
            f"scan {sid!r}: the landmarks do not match a face (alignment RMS {rms_mm:.1f} mm "
            f"on {n_in} inliers, limit {cfg.max_align_rms_mm:g} mm; scale {sim.s:.4g} "
            f"scan units per metre)",
            "is this a head scan? check the landmarks stage's QA images",
        )
    used = np.zeros(68, dtype=bool)
    used[idx[sim.inliers]] = True
    return sim, used, conf, source, free


def fit_flame_to_scan(cfg, scan, lmk3d, valid, spread, flame, rng: np.random.Generator) -> FitResult:
    """Fit FLAME to ``scan`` given the lifted landmarks (68 points, validity, multi-view spread).

    ``cfg``: the fit-flame settings (:class:`headprep.stages.fit_flame.Config`'s fields).
    Raises StageError E621-E624 (see :mod:`headprep.stages.fit_flame`).
    """
    sid = scan.scan_id
    verts_scan = np.asarray(scan.vertices, dtype=np.float64)
    n_bad = int((~np.isfinite(verts_scan)).any(axis=1).sum())
    if n_bad:
        raise StageError(
            "E623",
            f"scan {sid!r}: {n_bad} vertices are NaN or infinite; the fit cannot run",
            "re-export the scan (the loader reports E104 for such files)",
        )
    lmk3d = np.asarray(lmk3d, dtype=np.float64).reshape(68, 3)
    valid = np.asarray(valid, dtype=bool).reshape(68) & np.isfinite(lmk3d).all(axis=1)
    spread = np.asarray(spread, dtype=np.float64).reshape(68)
    lmk3d = np.where(valid[:, None], lmk3d, 0.0)
    layer = flame.layer(n_shape=cfg.n_shape, n_expr=cfg.n_expr)
    fj = FlameJacobian(layer)
    L = fj.layout
    faces = np.asarray(flame.faces, dtype=np.int64)
    lmk_vid = faces[flame.lmk_faces]
    tmpl_lmk = np.einsum("lk,lkd->ld", flame.lmk_bary, flame.v_template[lmk_vid])

    sim, used, conf, unit_source, free_scale = _align(cfg, sid, tmpl_lmk, lmk3d, valid, spread, scan)
    found = getattr(scan, "unit_choice", None)
    flags = list(found.flags) if found is not None else []
    if unit_source.startswith("corrected:"):
        flags.append(f"unit_{unit_source}")
    if unit_source == "estimated" and "scale_estimated" not in flags:
        flags.append("scale_estimated")
    if (valid[INNER] & ~used[INNER]).sum() > valid[INNER].sum() / 3:
        flags.append("many_landmark_outliers")
    T0 = sim.inverse_matrix()
    lmk_f = apply(T0, lmk3d)
    if cfg.contour_weight > 0:
        used[:17] = valid[:17]
    lmk_w = conf * np.where(np.arange(68) < 17, cfg.contour_weight, 1.0)
    center = lmk_f[used & (np.arange(68) >= 17)].mean(axis=0)

    regions = build_regions(flame, tuple(cfg.exclude_regions), cfg.exclude_mouth_ring)
    plane0 = neck_plane(flame.v_template, regions.neck_ring, center)
    n_qa = QA_SAMPLES if cfg.qa_size > 0 else 0
    both = sample_scan(
        verts_scan,
        np.asarray(scan.faces, dtype=np.int64),
        T0,
        center,
        cfg.crop_radius_m,
        plane0,
        cfg.sample_plane_margin_m,
        cfg.n_samples + n_qa,
        rng,
    )
    n_fit = min(cfg.n_samples, len(both.points))
    cloud = ScanCloud(both.points[:n_fit], both.normals[:n_fit], cKDTree(both.points[:n_fit]))
    gate0 = cfg.gate_mm[0] / 1000.0
    close = closest_on_mesh(cloud.points, flame.v_template, faces) if len(cloud.points) else None
    near = close.dist <= gate0 if close is not None else np.zeros(0, dtype=bool)
    if near.sum() < min(100, cfg.n_samples // 10):
        raise StageError(
            "E624",
            f"scan {sid!r}: only {int(near.sum())} of {len(cloud.points)} scan samples lie "
            f"within {cfg.gate_mm[0]:g} mm of the landmark-aligned FLAME head",
            "is this a head scan, and do the landmarks sit on its face?",
        )
    cos = np.einsum(
        "nd,nd->n", triangle_normals(flame.v_template, faces)[close.face_id[near]], cloud.normals[near]
    )
    flipped = bool(np.median(cos) < 0)
    if flipped:
        cloud = ScanCloud(cloud.points, -cloud.normals, cloud.tree)
        flags.append("scan_normals_flipped")

    free = ("log_scale",) if free_scale else ()
    rigid = ("global_orient", "transl") + free
    mid = rigid + ("betas", "expression", "neck_pose", "jaw_pose")
    plans = [
        StagePlan(
            name=name, active=act, iterations=it, gate=g / 1000.0, w_lmk=wl, data_scale=ds, prior_scale=ps
        )
        for name, act, it, g, wl, ds, ps in zip(
            STAGES,
            (rigid, mid, mid, mid + ("leye_pose", "reye_pose")),
            cfg.iterations,
            cfg.gate_mm,
            cfg.w_lmk,
            (1.0, 0.0, 1.0, 1.0),
            (1.0, cfg.lmk_prior_scale, 1.0, 1.0),
        )
    ]
    weights = Weights.from_config(cfg)
    opts = SolverOptions.from_config(cfg, crop_center=center)
    ids = np.flatnonzero(used)
    problem = Problem(
        fj, regions, cloud, (lmk_vid[ids], flame.lmk_bary[ids]), lmk_f[ids], lmk_w[ids], weights, opts
    )
    try:
        state = solve(problem, np.zeros(L.size), plans, opts)
    except Diverged as exc:
        raise StageError(
            "E623",
            f"scan {sid!r}: the FLAME fit diverged ({exc})",
            "check the scan and landmarks QA; lower the fit-flame weights or raise the priors",
        ) from exc
    x = state.x
    k = float(np.exp(-L.get(x, "log_scale")[0]))
    T = np.diag([k, k, k, 1.0]) @ T0
    verts = fj.vertices(x) * k  # FLAME frame (FlameLayer(params).vertices)

    # -- errors in the final FLAME frame
    lmk_model = np.einsum("lk,lkd->ld", flame.lmk_bary, verts[lmk_vid])
    res_mm = np.where(valid, np.linalg.norm(lmk_model - apply(T, lmk3d), axis=1) * 1000.0, np.nan)
    lmk_rms = float(np.sqrt(np.mean(res_mm[used] ** 2)))
    fin = ScanCloud(cloud.points * k, cloud.normals, cloud.tree)
    close = closest_on_mesh(fin.points, verts, faces)
    plane = neck_plane(verts, regions.neck_ring, center * k)
    # the report gate: the fit's normal and plane gates, the crop sphere scaled with the fit
    rep = replace(opts.gate(cfg.report_gate_mm / 1000.0), center=center * k, radius=cfg.crop_radius_m * k)
    kept = gate_s2m(fin, close, triangle_normals(verts, faces), regions, plane, rep)
    on_face = kept & regions.face[close.face_id]
    d_mm = close.dist * 1000.0
    if on_face.sum() >= 10:
        s2m_med, s2m_p90 = float(np.median(d_mm[on_face])), float(np.percentile(d_mm[on_face], 90))
    else:
        s2m_med = s2m_p90 = float("nan")
        flags.append("no_face_pairs")
    cov_pairs = pairs_m2s(
        ScanCloud(fin.points, fin.normals, cKDTree(fin.points)),
        verts,
        vertex_normals(verts, faces),
        regions.m2s_vertices,
        cfg.gate_mm[-1] / 1000.0,
        cfg.max_normal_deg,
    )
    coverage = len(cov_pairs.vertex) / max(len(regions.m2s_vertices), 1)

    # -- flags
    pose_angles = [np.linalg.norm(L.get(x, n)) for n in ("neck_pose", "jaw_pose", "leye_pose", "reye_pose")]
    checks = [
        (lmk_rms > cfg.max_lmk_rms_mm, "lmk_rms_high"),
        (s2m_med > cfg.max_s2m_median_mm, "s2m_median_high"),
        (s2m_p90 > cfg.max_s2m_p90_mm, "s2m_p90_high"),
        (np.abs(L.get(x, "betas")).max() > cfg.max_abs_beta, "betas_extreme"),
        (cfg.n_expr > 0 and np.abs(L.get(x, "expression")).max() > cfg.max_abs_expr, "expression_extreme"),
        (max(pose_angles) > cfg.max_pose_rad, "pose_extreme"),
        (coverage < cfg.min_face_coverage, "low_face_coverage"),
    ]
    flags += [name for bad, name in checks if bad]
    qa = None
    if cfg.qa_size > 0:
        # the QA picture uses the fit samples plus extra ones, with the same report gates
        extra = ScanCloud(both.points[n_fit:] * k, both.normals[n_fit:] * (-1 if flipped else 1), None)
        qa_pts = np.concatenate([fin.points, extra.points])
        qa_nrm = np.concatenate([fin.normals, extra.normals])
        c2 = closest_on_mesh(extra.points, verts, faces) if len(extra.points) else None
        k2 = (
            gate_s2m(extra, c2, triangle_normals(verts, faces), regions, plane, rep)
            if c2
            else np.zeros(0, bool)
        )
        qa_err = np.concatenate([d_mm, c2.dist * 1000.0 if c2 else np.zeros(0)])
        qa = render_qa(
            qa_pts, qa_nrm, qa_err, np.concatenate([kept, k2]), verts, faces, size=cfg.qa_size, rng=rng
        )
    LOG.debug(
        "fit-flame %s: iterations %s lmk %.2f mm s2m median %.2f p90 %.2f flags %s",
        sid,
        state.iterations,
        lmk_rms,
        s2m_med,
        s2m_p90,
        flags,
    )
    return FitResult(
        params={f.name: L.get(x, f.name).copy() for f in fields(FlameParams)},
        scale=float(k / sim.s),
        T_scan_to_flame=T,
        vertices=verts,
        faces=faces,
        errors=FitErrors(
            lmk_residual_mm=res_mm,
            lmk_rms_mm=lmk_rms,
            s2m_median_mm=s2m_med,
            s2m_p90_mm=s2m_p90,
            face_coverage=float(coverage),
        ),
        iterations=tuple(int(i) for i in state.iterations),
        unit_source=unit_source,
        flags=tuple(flags),
        qa_image=qa,
        scan_unit=scan.unit,
        m_per_unit=scan.unit_to_m,
    )
