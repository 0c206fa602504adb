"""Linear blend skinning as pure tensor functions (smplx ``lbs.py`` semantics).

Shapes: B batch, V vertices, J joints (5 for FLAME), K blend components, P = 9 (J-1) pose
feature size. Works in float32 and float64; every function is batched.
"""

import torch
from torch import Tensor


def batch_rodrigues(rot_vecs: Tensor, epsilon: float = 1e-8) -> Tensor:
    """Axis-angle (N, 3) -> rotation matrices (N, 3, 3).

    Uses smplx's convention angle = ||r + eps|| so that zero gives exactly the identity.
    """
    angle = torch.norm(rot_vecs + epsilon, dim=1, keepdim=True)  # (N, 1)
    axis = rot_vecs / angle
    cos = torch.cos(angle)[:, :, None]
    sin = torch.sin(angle)[:, :, None]
    rx, ry, rz = axis[:, 0], axis[:, 1], axis[:, 2]
    zeros = torch.zeros_like(rx)
    # K = [a]_x, the cross-product matrix of the unit axis.
    K = torch.stack([zeros, -rz, ry, rz, zeros, -rx, -ry, rx, zeros], dim=1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=rot_vecs.dtype, device=rot_vecs.device)[None]
    return eye + sin * K + (1 - cos) * torch.bmm(K, K)


def transform_mat(R: Tensor, t: Tensor) -> Tensor:
    """(N, 3, 3), (N, 3, 1) -> (N, 4, 4) homogeneous [R | t]."""
    top = torch.cat([R, t], dim=2)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[:, :, 3] = 1
    return torch.cat([top, bottom], dim=1)


def batch_rigid_transform(rot_mats: Tensor, joints: Tensor, parents: Tensor) -> tuple[Tensor, Tensor]:
    """Forward kinematics.

    Args:
        rot_mats: (B, J, 3, 3) local rotations.
        joints: (B, J, 3) rest joint locations.
        parents: (J,) long, parents[0] = -1.

    Returns:
        posed_joints (B, J, 3) and A (B, J, 4, 4): the rest-pose-removed transforms that
        map rest-pose points to posed points for each joint.
    """
    B, J = joints.shape[:2]
    joints = joints[..., None]  # (B, J, 3, 1)
    rel = joints.clone()
    rel[:, 1:] = joints[:, 1:] - joints[:, parents[1:]]
    local = transform_mat(rot_mats.reshape(-1, 3, 3), rel.reshape(-1, 3, 1)).reshape(B, J, 4, 4)
    chain = [local[:, 0]]
    for j in range(1, J):
        chain.append(torch.matmul(chain[int(parents[j])], local[:, j]))
    G = torch.stack(chain, dim=1)  # (B, J, 4, 4)
    posed_joints = G[:, :, :3, 3]
    # A = G with translation t - R_G J (remove the rest pose).
    rest = torch.matmul(G[:, :, :3, :3], joints)  # (B, J, 3, 1)
    A = G.clone()
    A[:, :, :3, 3] = G[:, :, :3, 3] - rest[..., 0]
    return posed_joints, A


def pose_feature(rot_mats: Tensor) -> Tensor:
    """(B, J, 3, 3) -> (B, 9 (J-1)): flattened (R_k - I) of the non-root joints."""
    B = rot_mats.shape[0]
    eye = torch.eye(3, dtype=rot_mats.dtype, device=rot_mats.device)
    return (rot_mats[:, 1:] - eye).reshape(B, -1)


def lbs(
    coeffs: Tensor,
    pose: Tensor,
    v_template: Tensor,
    shapedirs: Tensor,
    posedirs: Tensor,
    J_regressor: Tensor,
    parents: Tensor,
    lbs_weights: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Blend shapes + pose correctives + skinning, exactly as smplx.lbs.lbs.

    Args:
        coeffs: (B, K) blend coefficients (identity then expression).
        pose: (B, 3 J) axis-angle per joint (global first).
        v_template: (V, 3).
        shapedirs: (V, 3, K).
        posedirs: (P, 3 V) (smplx layout: rows are pose features, columns vertex-major xyz).
        J_regressor: (J, V) dense.
        parents: (J,) long.
        lbs_weights: (V, J).

    Returns:
        vertices (B, V, 3), posed joints (B, J, 3), A (B, J, 4, 4).
    """
    B = coeffs.shape[0]
    # 1. v_shaped[b, v, d] = template[v, d] + sum_k coeffs[b, k] shapedirs[v, d, k]
    v_shaped = v_template[None] + torch.einsum("bk,vdk->bvd", coeffs, shapedirs)
    # 2. J[b, j, d] = sum_v Jreg[j, v] v_shaped[b, v, d]
    joints = torch.einsum("jv,bvd->bjd", J_regressor, v_shaped)
    # 3. rotations and pose correctives: v_posed = v_shaped + feat @ posedirs
    rot = batch_rodrigues(pose.reshape(-1, 3)).reshape(B, -1, 3, 3)
    feat = pose_feature(rot)
    v_posed = v_shaped + torch.matmul(feat, posedirs).reshape(B, -1, 3)
    # 4. kinematics and skinning: T[b, v] = sum_j w[v, j] A[b, j]
    posed_joints, A = batch_rigid_transform(rot, joints, parents)
    T = torch.einsum("vj,bjmn->bvmn", lbs_weights, A)
    homo = torch.cat([v_posed, torch.ones_like(v_posed[..., :1])], dim=2)
    verts = torch.matmul(T, homo[..., None])[:, :, :3, 0]
    return verts, posed_joints, A


def vertices_to_landmarks(vertices: Tensor, faces: Tensor, lmk_faces: Tensor, lmk_bary: Tensor) -> Tensor:
    """Barycentric landmarks: (B, V, 3), (F, 3), (L,), (L, 3) -> (B, L, 3)."""
    tri = vertices[:, faces[lmk_faces]]  # (B, L, 3 corners, 3)
    return torch.einsum("blkd,lk->bld", tri, lmk_bary.to(vertices.dtype))
