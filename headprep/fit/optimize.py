"""The staged non-rigid FLAME fit: Levenberg-Marquardt on robust, linearised residuals.

Energy (FLAME frame, metres; ``rho(r) = k^2 r^2 / (r^2 + k^2)``, Geman-McClure, knee k)::

    E = w_s2m mean_i omega_i rho(n_i . (c_i(x) - p_i))        scan sample -> FLAME surface
      + w_m2s mean_j rho(m_j . (v_j(x) - q_j))                FLAME face vertex -> scan
      + w_lmk sum_l c_l |lmk_l(x) - L_l|^2                    51 inner (+ contour) landmarks
      + w_shape |beta|^2 + w_expr |psi|^2 + w_neck |theta_neck|^2 + w_jaw |theta_jaw|^2
      + w_eyes (|theta_leye|^2 + |theta_reye|^2)

``c_i(x)`` is the barycentric point of the scan sample's closest FLAME face and ``n_i`` that
face's normal (point-to-plane), both refreshed every ``corr_every`` iterations; ``m_j`` is the
scan normal at the nearest scan sample ``q_j``. Every data residual is linear in the FLAME
vertices, ``r = A v(x) - b`` with a sparse ``A``, so the Gauss-Newton matrix is
``(A Jv)^T W (A Jv)`` with the analytic vertex Jacobian ``Jv`` (:mod:`flame_jac`). Robust
weights are iteratively re-weighted (IRLS); a step is accepted only if the true robust
energy drops, else the damping grows (Levenberg-Marquardt with Marquardt scaling).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from headprep.fit.correspond import (
    FlameRegions,
    S2MGate,
    ScanCloud,
    closest_on_mesh,
    gate_s2m,
    neck_plane,
    pairs_m2s,
    triangle_normals,
)
from headprep.fit.flame_jac import FlameJacobian
from headprep.geometry.mesh_sampling import vertex_normals

LOG = logging.getLogger("headprep")


class Diverged(RuntimeError):
    """The solver met non-finite values or left the parameter bounds."""


@dataclass(frozen=True)
class StagePlan:
    """One solver pass: which blocks move, the distance gate, the landmark weight, and scales
    of the dense terms (0: a landmark-only pass, no correspondences) and of the priors."""

    name: str
    active: tuple[str, ...]
    iterations: int
    gate: float  # metres
    w_lmk: float
    data_scale: float = 1.0
    prior_scale: float = 1.0


@dataclass(frozen=True)
class Weights:
    """Term weights of the energy (module docstring) and the robust knee."""

    w_s2m: float
    w_m2s: float
    w_shape: float
    w_expr: float
    w_neck: float
    w_jaw: float
    w_eyes: float
    knee: float  # metres
    face_weight: float  # multiplier of s2m pairs on the FLAME 'face' region
    w_scale: float = 0.0  # prior on log_scale^2 (the free scale relative to its estimate)

    @classmethod
    def from_config(cls, cfg) -> Weights:
        """From fit-flame's settings (same names; ``knee_mm`` in mm; no scale prior when
        ``scale_mode = "estimate"``)."""
        same = ("w_s2m", "w_m2s", "w_shape", "w_expr", "w_neck", "w_jaw", "w_eyes", "face_weight")
        return cls(
            **{name: getattr(cfg, name) for name in same},
            knee=cfg.knee_mm / 1000.0,
            w_scale=0.0 if cfg.scale_mode == "estimate" else cfg.w_scale,
        )


@dataclass(frozen=True)
class SolverOptions:
    """Levenberg-Marquardt settings and the scan-to-model gates kept fixed over the passes."""

    corr_every: int
    lm_lambda: float
    ftol: float
    xtol: float  # metres: a step moving no vertex further counts as converged
    max_abs_param: float
    max_normal_deg: float
    lips_normal_deg: float
    crop_center: np.ndarray
    crop_radius: float
    plane_margin: float

    @classmethod
    def from_config(cls, cfg, crop_center: np.ndarray) -> SolverOptions:
        """From fit-flame's settings (same names; lengths in mm or m there, metres here) and
        the centre of the crop sphere (FLAME frame)."""
        same = ("corr_every", "lm_lambda", "ftol", "max_abs_param", "max_normal_deg", "lips_normal_deg")
        return cls(
            **{name: getattr(cfg, name) for name in same},
            xtol=cfg.xtol_mm / 1000.0,
            crop_center=crop_center,
            crop_radius=cfg.crop_radius_m,
            plane_margin=cfg.neck_plane_margin_m,
        )

    def gate(self, distance: float) -> S2MGate:
        """The scan-to-model gate of a pass with this distance gate (metres)."""
        return S2MGate(
            distance=distance,
            max_normal_deg=self.max_normal_deg,
            lips_normal_deg=self.lips_normal_deg,
            center=self.crop_center,
            radius=self.crop_radius,
            plane_margin=self.plane_margin,
        )


@dataclass
class FitState:
    """The solver's result: the fitting vector and per-stage iteration counts."""

    x: np.ndarray
    iterations: list[int] = field(default_factory=list)
    energy: float = float("nan")


def gm(r: np.ndarray, k: float) -> np.ndarray:
    """Geman-McClure ``k^2 r^2 / (r^2 + k^2)`` (about r^2 for |r| << k, saturates at k^2)."""
    r2 = r * r
    return k * k * r2 / (r2 + k * k)


def gm_irls(r: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight ``rho'(r) / (2 r) = k^4 / (r^2 + k^2)^2``."""
    return (k * k / (r * r + k * k)) ** 2


class Problem:
    """Residual bookkeeping for one scan; see the module docstring for the energy."""

    def __init__(
        self,
        model: FlameJacobian,
        regions: FlameRegions,
        cloud: ScanCloud,
        lmk_bary_rows,
        lmk_target: np.ndarray,
        lmk_conf: np.ndarray,
        weights: Weights,
        opts: SolverOptions,
    ):
        self.model = model
        self.regions = regions
        self.cloud = cloud
        self.faces = regions.faces
        self.V = model.layer.v_template.shape[0]
        self.lmk_vid, self.lmk_b = lmk_bary_rows  # (L, 3) vertex ids and barycentrics
        self.lmk_target = lmk_target
        self.lmk_conf = lmk_conf
        self.w = weights
        self.opts = opts
        L = model.layout
        self.base_prior = np.zeros(L.size)
        for name, wv in (
            ("betas", weights.w_shape),
            ("expression", weights.w_expr),
            ("neck_pose", weights.w_neck),
            ("jaw_pose", weights.w_jaw),
            ("leye_pose", weights.w_eyes),
            ("reye_pose", weights.w_eyes),
            ("log_scale", weights.w_scale),
        ):
            self.base_prior[L.slices[name]] = wv
        self.prior_w = self.base_prior

    # -- correspondences -------------------------------------------------------------------
    def update(self, verts: np.ndarray, plan: StagePlan) -> None:
        """Refresh closest points, gates and the sparse residual operator at ``verts``."""
        self.prior_w = self.base_prior * plan.prior_scale
        if plan.data_scale > 0:
            self._update_dense(verts, plan.gate, plan.data_scale)
        else:
            self._dense = ([], [], [], [], [], [])
            self.n_s2m = self.n_m2s = 0
        self._assemble(plan.w_lmk)

    def _update_dense(self, verts: np.ndarray, gate: float, data_scale: float) -> None:
        F = self.faces
        fn = triangle_normals(verts, F)
        close = closest_on_mesh(self.cloud.points, verts, F)
        plane = neck_plane(verts, self.regions.neck_ring, self.opts.crop_center)
        keep = gate_s2m(self.cloud, close, fn, self.regions, plane, self.opts.gate(gate))
        idx = np.flatnonzero(keep)
        face, bary, n = close.face_id[idx], close.bary[idx], fn[close.face_id[idx]]
        p = self.cloud.points[idx]
        m = pairs_m2s(
            self.cloud,
            verts,
            vertex_normals(verts, F),
            self.regions.m2s_vertices,
            gate,
            self.opts.max_normal_deg,
        )
        rows, cols, vals, b, wts, kind = [], [], [], [], [], []
        # s2m: r = sum_k bary_k n . v[F[face, k]] - n . p
        ns = len(idx)
        r_s = np.repeat(np.arange(ns), 9)
        vid = F[face]  # (ns, 3)
        c_s = (3 * vid[:, :, None] + np.arange(3)[None, None]).reshape(-1)
        v_s = (bary[:, :, None] * n[:, None, :]).reshape(-1)
        rows.append(r_s), cols.append(c_s), vals.append(v_s)
        b.append(np.einsum("nd,nd->n", n, p))
        omega = np.where(self.regions.face[face], self.w.face_weight, 1.0)
        wts.append(data_scale * self.w.w_s2m * omega / max(omega.sum(), 1.0))
        kind.append(np.zeros(ns, dtype=np.int8))
        # m2s: r = m . v[j] - m . q
        nm = len(m.vertex)
        off = ns
        rows.append(off + np.repeat(np.arange(nm), 3))
        cols.append((3 * m.vertex[:, None] + np.arange(3)[None]).reshape(-1))
        vals.append(m.normal.reshape(-1))
        b.append(np.einsum("nd,nd->n", m.normal, m.target))
        wts.append(np.full(nm, data_scale * self.w.w_m2s / max(nm, 1)))
        kind.append(np.zeros(nm, dtype=np.int8))
        self._dense = (rows, cols, vals, b, wts, kind)
        self.n_s2m, self.n_m2s = ns, nm

    def _assemble(self, w_lmk: float) -> None:
        rows, cols, vals, b, wts, kind = (list(a) for a in self._dense)
        # landmarks: 3 rows each, r = sum_k b_k v[vid_k] - target
        off = self.n_s2m + self.n_m2s
        nl = len(self.lmk_target)
        rl = off + (3 * np.arange(nl)[:, None, None] + np.arange(3)[None, None, :])  # (L, 1, 3)
        rl = np.broadcast_to(rl, (nl, 3, 3)).reshape(-1)
        cl = (3 * self.lmk_vid[:, :, None] + np.arange(3)[None, None, :]).reshape(-1)
        vl = np.broadcast_to(self.lmk_b[:, :, None], (nl, 3, 3)).reshape(-1)
        rows.append(rl), cols.append(cl), vals.append(vl)
        b.append(self.lmk_target.reshape(-1))
        wts.append(np.repeat(w_lmk * self.lmk_conf, 3))
        kind.append(np.ones(3 * nl, dtype=np.int8))
        n_rows = off + 3 * nl
        self.A = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, 3 * self.V)
        )
        self.b = np.concatenate(b)
        self.row_w = np.concatenate(wts)
        self.robust = np.concatenate(kind) == 0
        # the Jacobian is only needed at the vertices some residual touches
        self.used = np.unique(self.A.indices // 3)
        self.A_used = self.A[:, (3 * self.used[:, None] + np.arange(3)).reshape(-1)]

    # -- energy ----------------------------------------------------------------------------
    def residuals(self, verts: np.ndarray) -> np.ndarray:
        return self.A @ verts.reshape(-1) - self.b

    def energy(self, x: np.ndarray, verts: np.ndarray) -> float:
        r = self.residuals(verts)
        k = self.w.knee
        data = np.where(self.robust, gm(r, k), r * r)
        return float(self.row_w @ data + self.prior_w @ (x * x))

    def normal_equations(self, x: np.ndarray, active: np.ndarray):
        verts, Jv = self.model.vertices_and_jacobian(x, active, self.used)
        r = self.residuals(verts)
        w = self.row_w * np.where(self.robust, gm_irls(r, self.w.knee), 1.0)
        sw = np.sqrt(w)
        G = (sp.diags(sw) @ self.A_used) @ Jv.reshape(3 * len(self.used), len(active))  # (R, P)
        H = G.T @ G
        g = G.T @ (sw * r)
        pw = self.prior_w[active]
        H[np.diag_indices_from(H)] += pw
        g += pw * x[active]
        return verts, H, g


def solve(problem: Problem, x0: np.ndarray, plans: list[StagePlan], opts: SolverOptions) -> FitState:
    """Run the stages; raises :class:`Diverged` on non-finite values or runaway parameters."""
    model = problem.model
    x = np.array(x0, dtype=np.float64)
    state = FitState(x)
    for plan in plans:
        active = model.layout.indices(plan.active)
        lam = opts.lm_lambda
        small = stall = 0
        best = np.inf
        done = 0
        for it in range(plan.iterations):
            verts = model.vertices(x)
            _check(verts, x, opts)
            if it % opts.corr_every == 0:
                problem.update(verts, plan)
            e0 = problem.energy(x, verts)
            # correspondence updates can end in a small limit cycle: stop when the energy after
            # the update has not reached a new low for three iterations
            stall = stall + 1 if e0 > best * (1.0 - opts.ftol) else 0
            best = min(best, e0)
            if stall >= 3:
                break
            done = it + 1
            _, H, g = problem.normal_equations(x, active)
            if not (np.isfinite(H).all() and np.isfinite(g).all() and np.isfinite(e0)):
                raise Diverged(f"non-finite energy or gradient in stage {plan.name!r}, iteration {it}")
            d = np.maximum(np.diag(H), 1e-12 * max(float(np.diag(H).max()), 1e-30))
            accepted = False
            for _ in range(8):
                try:
                    step = np.linalg.solve(H + lam * np.diag(d), -g)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                xn = x.copy()
                xn[active] += step
                vn = model.vertices(xn)
                e1 = problem.energy(xn, vn) if np.isfinite(vn).all() else np.inf
                if e1 < e0:
                    accepted = True
                    move = float(np.abs(vn - verts).max())
                    x = xn
                    lam = max(lam / 3.0, 1e-9)
                    break
                lam *= 4.0
            rel = (e0 - e1) / max(e0, 1e-300) if accepted else 0.0
            move = move if accepted else 0.0
            LOG.debug(
                "fit %s it %d E %.4e -> %.4e lam %.1e move %.2e s2m %d m2s %d",
                plan.name,
                it,
                e0,
                e1 if accepted else e0,
                lam,
                move,
                problem.n_s2m,
                problem.n_m2s,
            )
            # converged: two steps in a row that barely lower the energy or barely move the mesh
            small = small + 1 if (rel < opts.ftol or move < opts.xtol) else 0
            if small >= 2:
                break
        state.iterations.append(done)
        state.x = x
        state.energy = problem.energy(x, model.vertices(x))
        _check(model.vertices(x), x, opts)
    return state


def _check(verts: np.ndarray, x: np.ndarray, opts: SolverOptions) -> None:
    if not (np.isfinite(x).all() and np.isfinite(verts).all()):
        raise Diverged("non-finite parameters or vertices")
    if np.abs(x).max() > opts.max_abs_param:
        raise Diverged(f"a parameter left the bound |x| <= {opts.max_abs_param:g} ({np.abs(x).max():.3g})")
