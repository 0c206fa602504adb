"""FLAME vertices and their Jacobian with respect to a flat fitting vector (float64, torch).

The fitting vector ``x`` concatenates named blocks (:data:`BLOCKS`): global_orient (3),
transl (3), betas (n_shape), expression (n_expr), neck, jaw, leye, reye (3 each) and
``log_scale`` (1). The model point is ``exp(log_scale) * (FLAME(params) + transl)``: the
scale is only freed when the scan's unit is unknown (it multiplies about the FLAME origin).

Jacobian: the blend coefficients enter linearly for a fixed pose, so their block is
analytic, ``dv/dc = M_v S_v + sum_k w_vk dtA_k/dJ . (J_reg S)`` with ``M_v`` the blended
rotation of vertex v and ``tA_k`` the rest-pose-removed joint translations; the 15 pose
values use closed-form derivatives of Rodrigues' formula and of the 5-joint kinematic chain
(:func:`pose_kinematics`), pushed through the skinning and the pose correctives.
"""

from __future__ import annotations

import numpy as np
import torch

from headprep.flame.lbs import batch_rigid_transform, batch_rodrigues, pose_feature
from headprep.flame.model import POSE_NAMES, FlameLayer, FlameParams

PRIOR_BLOCKS = ("betas", "expression", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")


class ParamLayout:
    """Named slices of the flat fitting vector."""

    def __init__(self, n_shape: int, n_expr: int):
        sizes = [
            ("global_orient", 3),
            ("transl", 3),
            ("betas", n_shape),
            ("expression", n_expr),
            ("neck_pose", 3),
            ("jaw_pose", 3),
            ("leye_pose", 3),
            ("reye_pose", 3),
            ("log_scale", 1),
        ]
        self.slices: dict[str, slice] = {}
        start = 0
        for name, n in sizes:
            self.slices[name] = slice(start, start + n)
            start += n
        self.size = start
        self.n_shape, self.n_expr = n_shape, n_expr

    def indices(self, names: tuple[str, ...]) -> np.ndarray:
        return np.concatenate([np.arange(self.size)[self.slices[n]] for n in names])

    def get(self, x: np.ndarray, name: str) -> np.ndarray:
        return np.asarray(x[self.slices[name]])

    def to_params(self, x: np.ndarray) -> FlameParams:
        """FlameParams (batch 1, float64) of ``x`` (the scale is not a FLAME parameter)."""
        t = lambda n: torch.as_tensor(self.get(x, n), dtype=torch.float64)[None]  # noqa: E731
        return FlameParams(t("betas"), t("expression"), *(t(n) for n in POSE_NAMES), transl=t("transl"))


class FlameJacobian:
    """Forward pass and Jacobian of the scaled FLAME vertices w.r.t. the fitting vector."""

    def __init__(self, layer: FlameLayer):
        self.layer = layer
        self.layout = ParamLayout(layer.n_shape, layer.n_expr)
        self._S = layer.shapedirs  # (V, 3, K)
        self._JS = torch.einsum("jv,vdk->jdk", layer.J_regressor, layer.shapedirs)  # (J, 3, K)
        self._J0 = layer.J_regressor @ layer.v_template  # (J, 3)
        self._parents = layer.parents.numpy()
        self._rows_cache: _Rows | None = None

    def _split(self, x: np.ndarray):
        L = self.layout
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64))
        coeffs = torch.cat([xt[L.slices["betas"]], xt[L.slices["expression"]]])
        pose = torch.cat([xt[L.slices[n]] for n in POSE_NAMES])
        return coeffs, pose, xt[L.slices["transl"]], float(x[L.slices["log_scale"]][0])

    def _skin(self, pose: torch.Tensor, v_shaped: torch.Tensor, joints: torch.Tensor):
        """LBS of a fixed shaped template (V, 3) for one pose (15,) -> vertices (V, 3), A (J, 4, 4),
        the pose-corrected template v_posed (V, 3)."""
        ly = self.layer
        rot = batch_rodrigues(pose.reshape(-1, 3)).reshape(1, -1, 3, 3)
        v_posed = v_shaped[None] + (pose_feature(rot) @ ly.posedirs).reshape(1, -1, 3)
        _, A = batch_rigid_transform(rot, joints[None], ly.parents)
        T = torch.einsum("vj,bjmn->bvmn", ly.weights, A)
        verts = (T[:, :, :3, :3] @ v_posed[..., None])[..., 0] + T[:, :, :3, 3]
        return verts[0], A[0], v_posed[0]

    def vertices(self, x: np.ndarray) -> np.ndarray:
        """(V, 3) model points ``exp(log_scale) (FLAME + transl)``."""
        coeffs, pose, transl, log_s = self._split(x)
        v_shaped = self.layer.v_template + self._S @ coeffs
        joints = self._J0 + self._JS @ coeffs
        verts, _, _ = self._skin(pose, v_shaped, joints)
        return (np.exp(log_s) * (verts + transl)).numpy()

    def _rows(self, vids: np.ndarray | None) -> _Rows:
        """The per-vertex bases at ``vids`` (all vertices for None), kept while ``vids`` repeats
        (the solver asks for the same rows until its correspondences change)."""
        key = None if vids is None else np.asarray(vids, dtype=np.int64)
        last = self._rows_cache
        if last is not None and (
            (key is None and last.vids is None)
            or (key is not None and last.vids is not None and np.array_equal(key, last.vids))
        ):
            return last
        ly = self.layer
        W = ly.weights.numpy()
        S = self._S.numpy()
        V = W.shape[0]
        P = ly.posedirs.numpy().reshape(-1, V, 3)  # (36, V, 3)
        if key is not None:
            W, S, P = W[key], S[key], P[:, key]
        c = np.ascontiguousarray
        self._rows_cache = _Rows(key, c(W), c(S), c(P))
        return self._rows_cache

    def vertices_and_jacobian(
        self, x: np.ndarray, active: np.ndarray, vids: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Model points (V, 3) and the Jacobian (U, 3, len(active)) for the active entries at the
        vertices ``vids`` (U of them; all V, in order, when None).

        Only the rows asked for are computed (a fit's residuals touch a few thousand of the
        vertices), in numpy float64, every block written straight into one output array.
        """
        L = self.layout
        coeffs, pose, transl, log_s = self._split(x)
        v_shaped = self.layer.v_template + self._S @ coeffs
        joints = self._J0 + self._JS @ coeffs
        verts_t, A_t, v_posed_t = self._skin(pose, v_shaped, joints)
        scale = float(np.exp(log_s))
        pts = (scale * (verts_t + transl)).numpy()
        rows = self._rows(vids)
        W, A = rows.W, A_t.numpy()
        v_posed = v_posed_t.numpy() if vids is None else v_posed_t.numpy()[rows.vids]
        U, J = W.shape
        index = np.arange(L.size)
        needed = {n for n in L.slices if np.isin(index[L.slices[n]], active).any()}
        M = (W @ A[:, :3, :3].reshape(J, 9)).reshape(U, 3, 3)  # blended rotation per vertex
        jac = np.zeros((U, 3, L.size))
        kin = pose_kinematics(pose.numpy(), joints.numpy(), self._parents)
        if needed & set(POSE_NAMES):
            # skinning: sum_k w_vk (dR_k v_posed + dt_k); correctives: M_v (P_v dfeat)
            dR = (W @ kin.dA[..., :3].reshape(J, -1)).reshape(U, 15, 3, 3)
            jp = np.einsum("vpab,vb->vap", dR, v_posed)
            jp += (W @ kin.dA[..., 3].reshape(J, -1)).reshape(U, 15, 3).transpose(0, 2, 1)
            dposed = (kin.dfeat @ rows.P.reshape(rows.P.shape[0], -1)).reshape(15, U, 3)
            jp += np.einsum("vab,pvb->vap", M, dposed)
            for i, name in enumerate(POSE_NAMES):
                jac[:, :, L.slices[name]] = jp[:, :, 3 * i : 3 * i + 3]
        if needed & {"betas", "expression"}:
            # coefficients enter linearly: M_v S_v + sum_k w_vk (dtA_k/dJ) (J_reg S)
            dtA_dc = np.einsum("iajd,jdk->iak", kin.dtA_dJ, self._JS.numpy())  # (J, 3, K)
            coeff = jac[:, :, L.slices["betas"].start : L.slices["expression"].stop]
            np.matmul(M, rows.S, out=coeff)
            coeff += (W @ dtA_dc.reshape(J, -1)).reshape(U, 3, -1)
        jac[:, :, L.slices["transl"]] = np.eye(3)
        if scale != 1.0:
            jac *= scale  # every block but log_scale's, which is set next
        jac[:, :, L.slices["log_scale"]] = (pts if vids is None else pts[rows.vids])[:, :, None]
        if not np.array_equal(active, index):
            jac = jac[:, :, np.asarray(active)]
        return pts, jac


class _Rows:
    """Per-vertex bases at a set of vertex ids: skinning weights W (U, J), blend shapes S
    (U, 3, K), pose correctives P (36, U, 3)."""

    def __init__(self, vids, W, S, P):
        self.vids, self.W, self.S, self.P = vids, W, S, P


def rodrigues_derivative(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R = exp([r]_x) (3, 3) and dR (3, 3, 3) with dR[i] = dR/dr_i (Gallego and Yezzi 2015:
    dR/dr_i = (r_i [r]_x + [r x (I - R) e_i]_x) R / |r|^2; [e_i]_x at r = 0)."""
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3), np.stack([_skew(e) for e in np.eye(3)])
    K = _skew(r / theta)
    R = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K
    S = _skew(r)
    dR = np.stack([(r[i] * S + _skew(np.cross(r, (np.eye(3) - R)[:, i]))) @ R / theta**2 for i in range(3)])
    return R, dR


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class _Kinematics:
    """Pose derivatives of the FLAME kinematic chain (J = 5 joints, P = 15 pose values).

    Attributes:
        dA: (J, P, 3, 4) derivatives of the rest-removed transforms A_k = G_k [I | -J_k].
        dfeat: (P, 36) derivatives of the pose feature (R_k - I), k = 1..4, row-major.
        dtA_dJ: (J, 3, J, 3) derivative of A_k's translation w.r.t. the rest joints (pose fixed).
    """

    def __init__(self, dA, dfeat, dtA_dJ):
        self.dA, self.dfeat, self.dtA_dJ = dA, dfeat, dtA_dJ


def pose_kinematics(pose: np.ndarray, joints: np.ndarray, parents: np.ndarray) -> _Kinematics:
    """Closed-form derivatives of forward kinematics (G_k = G_parent [R_k | J_k - J_parent])."""
    n = len(parents)
    P = 3 * n
    Rs, dRs = zip(*(rodrigues_derivative(pose[3 * k : 3 * k + 3]) for k in range(n)))
    G = np.zeros((n, 4, 4))
    dG = np.zeros((n, P, 4, 4))
    for k in range(n):
        local = np.eye(4)
        local[:3, :3] = Rs[k]
        local[:3, 3] = joints[k] - (joints[parents[k]] if k else 0.0)
        dlocal = np.zeros((P, 4, 4))
        dlocal[3 * k : 3 * k + 3, :3, :3] = dRs[k]
        if k == 0:
            G[k], dG[k] = local, dlocal
        else:
            p = parents[k]
            G[k] = G[p] @ local
            dG[k] = dG[p] @ local + G[p] @ dlocal
    dA = np.zeros((n, P, 3, 4))
    dA[..., :3] = dG[:, :, :3, :3]
    dA[..., 3] = dG[:, :, :3, 3] - np.einsum("kpab,kb->kpa", dG[:, :, :3, :3], joints)
    dfeat = np.zeros((P, 9 * (n - 1)))
    for k in range(1, n):
        dfeat[3 * k : 3 * k + 3, 9 * (k - 1) : 9 * k] = dRs[k].reshape(3, 9)
    # posed joint k = RG_parent (J_k - J_parent) + posed joint parent; tA_k = posed_k - RG_k J_k
    dpos = np.zeros((n, 3, n, 3))
    dpos[0, :, 0, :] = np.eye(3)
    for k in range(1, n):
        p = parents[k]
        dpos[k] = dpos[p]
        dpos[k, :, k, :] += G[p, :3, :3]
        dpos[k, :, p, :] -= G[p, :3, :3]
    dtA_dJ = dpos.copy()
    for k in range(n):
        dtA_dJ[k, :, k, :] -= G[k, :3, :3]
    return _Kinematics(dA, dfeat, dtA_dJ)
