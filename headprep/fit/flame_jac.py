"""FLAME vertices and their Jacobian with respect to a flat fitting vector (float64, torch).

The fitting vector ``x`` concatenates named blocks (:data:`BLOCKS`): global_orient (3),
transl (3), betas (n_shape), expression (n_expr), neck, jaw, leye, reye (3 each) and
``log_scale`` (1). The model point is ``exp(log_scale) * (FLAME(params) + transl)``: the
scale is only freed when the scan's unit is unknown (it multiplies about the FLAME origin).

Jacobian: the blend coefficients enter linearly for a fixed pose, so their block is
analytic, ``dv/dc = M_v S_v + sum_k w_vk dtA_k/dJ . (J_reg S)`` with ``M_v`` the blended
rotation of vertex v and ``tA_k`` the rest-pose-removed joint translations; the 15 pose
values go through forward-mode AD (``torch.func.jacfwd``) of the LBS with the shape held
fixed. One Jacobian of a 5023-vertex FLAME costs about 50 ms on one CPU thread.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.func import jacfwd

from headprep.flame.lbs import batch_rigid_transform, batch_rodrigues, pose_feature
from headprep.flame.model import POSE_NAMES, FlameLayer, FlameParams

PRIOR_BLOCKS = ("betas", "expression", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")


class ParamLayout:
    """Named slices of the flat fitting vector."""

    def __init__(self, n_shape: int, n_expr: int):
        sizes = [("global_orient", 3), ("transl", 3), ("betas", n_shape), ("expression", n_expr),
                 ("neck_pose", 3), ("jaw_pose", 3), ("leye_pose", 3), ("reye_pose", 3), ("log_scale", 1)]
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

    def _split(self, x: np.ndarray):
        L = self.layout
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64))
        coeffs = torch.cat([xt[L.slices["betas"]], xt[L.slices["expression"]]])
        pose = torch.cat([xt[L.slices[n]] for n in POSE_NAMES])
        return coeffs, pose, xt[L.slices["transl"]], float(x[L.slices["log_scale"]][0])

    def _skin(self, pose: torch.Tensor, v_shaped: torch.Tensor, joints: torch.Tensor):
        """LBS of a fixed shaped template (V, 3) for one pose (15,) -> (V, 3), A (J, 4, 4)."""
        ly = self.layer
        rot = batch_rodrigues(pose.reshape(-1, 3)).reshape(1, -1, 3, 3)
        v_posed = v_shaped[None] + (pose_feature(rot) @ ly.posedirs).reshape(1, -1, 3)
        _, A = batch_rigid_transform(rot, joints[None], ly.parents)
        T = torch.einsum("vj,bjmn->bvmn", ly.weights, A)
        verts = (T[:, :, :3, :3] @ v_posed[..., None])[..., 0] + T[:, :, :3, 3]
        return verts[0], A[0], rot

    def vertices(self, x: np.ndarray) -> np.ndarray:
        """(V, 3) model points ``exp(log_scale) (FLAME + transl)``."""
        coeffs, pose, transl, log_s = self._split(x)
        v_shaped = self.layer.v_template + self._S @ coeffs
        joints = self._J0 + self._JS @ coeffs
        verts, _, _ = self._skin(pose, v_shaped, joints)
        return (np.exp(log_s) * (verts + transl)).numpy()

    def vertices_and_jacobian(self, x: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model points (V, 3) and the Jacobian (V, 3, len(active)) for the active entries."""
        L = self.layout
        ly = self.layer
        coeffs, pose, transl, log_s = self._split(x)
        v_shaped = ly.v_template + self._S @ coeffs
        joints = self._J0 + self._JS @ coeffs
        verts, A, rot = self._skin(pose, v_shaped, joints)
        V = verts.shape[0]
        full = torch.zeros(V, 3, L.size, dtype=torch.float64)
        # pose: forward-mode AD through Rodrigues, pose correctives and kinematics
        jp = jacfwd(lambda p: self._skin(p, v_shaped, joints)[0])(pose)  # (V, 3, 15)
        for i, name in enumerate(POSE_NAMES):
            full[:, :, L.slices[name]] = jp[:, :, 3 * i : 3 * i + 3]
        # coefficients: M_v S_v + sum_k w_vk dtA_k/dc
        dtA = jacfwd(lambda j: batch_rigid_transform(rot, j[None], ly.parents)[1][0, :, :3, 3])(joints)
        dtA_dc = torch.einsum("iajd,jdk->iak", dtA, self._JS)  # (J, 3, K)
        M = torch.einsum("vj,jab->vab", ly.weights, A[:, :3, :3])
        jc = torch.einsum("vab,vbk->vak", M, self._S) + torch.einsum("vj,jak->vak", ly.weights, dtA_dc)
        full[:, :, L.slices["betas"]] = jc[:, :, : L.n_shape]
        full[:, :, L.slices["expression"]] = jc[:, :, L.n_shape :]
        full[:, :, L.slices["transl"]] = torch.eye(3, dtype=torch.float64)
        scale = float(np.exp(log_s))
        pts = scale * (verts + transl)
        full *= scale
        full[:, :, L.slices["log_scale"]] = pts[:, :, None]
        return pts.numpy(), full[:, :, torch.as_tensor(active)].numpy()
