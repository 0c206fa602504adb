"""The FLAME model as plain arrays plus a batched torch forward pass.

Frame: metres, +y up, the face looking along +z, +x the subject's left (FLAME's template
frame). Joints: 0 root/global, 1 neck, 2 jaw, 3 left eye, 4 right eye, parents
[-1, 0, 1, 1, 1]. Pose order [global, neck, jaw, leye, reye] (15 axis-angle values).

Both the real FLAME files (:mod:`headprep.flame.loader`) and the seeded stand-in
(:mod:`headprep.flame.standin`) produce a :class:`FlameModel`; everything downstream takes
either.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

from headprep.errors import FlameFileError
from headprep.flame.lbs import lbs, vertices_to_landmarks

FLAME_PARENTS = np.array([-1, 0, 1, 1, 1], dtype=np.int64)
POSE_NAMES = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
CANONICAL_JAW = 0.2  # rad about x: GANHead's canonical "mouth slightly open" pose


@dataclass(frozen=True)
class FlameModel:
    """FLAME arrays (float64, FLAME frame, metres).

    Attributes:
        v_template: (V, 3) mean head at zero pose.
        faces: (F, 3) int64.
        shapedirs: (V, 3, S) identity basis (S >= 100 used as 100).
        exprdirs: (V, 3, E) expression basis (E >= 50 used as 50).
        posedirs: (V, 3, 36) pose correctives (file layout).
        J_regressor: (5, V) dense, rows sum to 1.
        weights: (V, 5) LBS weights, rows sum to 1.
        parents: (5,) int64 with parents[0] = -1.
        lmk_faces: (68,) int64 face ids of the iBUG-68 embedding (17 contour + 51 inner).
        lmk_bary: (68, 3) barycentric weights.
        masks: region name -> vertex indices (``face``, ``scalp``, ``left_eyeball``, ...).
        name: where it came from (``"standin-seed0"``, ``"FLAME2020 generic_model.pkl"``).
    """

    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    exprdirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    lmk_faces: np.ndarray
    lmk_bary: np.ndarray
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = "flame"

    def __post_init__(self) -> None:
        V = self.v_template.shape[0]
        checks = [
            (self.v_template.shape == (V, 3), "v_template (V, 3)"),
            (self.faces.ndim == 2 and self.faces.shape[1] == 3, "faces (F, 3)"),
            (self.shapedirs.shape[:2] == (V, 3), "shapedirs (V, 3, S)"),
            (self.exprdirs.shape[:2] == (V, 3), "exprdirs (V, 3, E)"),
            (self.posedirs.shape == (V, 3, 36), "posedirs (V, 3, 36)"),
            (self.J_regressor.shape == (5, V), "J_regressor (5, V)"),
            (self.weights.shape == (V, 5), "weights (V, 5)"),
            (self.lmk_faces.shape == (68,) and self.lmk_bary.shape == (68, 3), "68-point embedding"),
        ]
        for ok, what in checks:
            if not ok:
                raise FlameFileError(
                    "E503",
                    f"FLAME model {self.name!r}: bad shape, expected {what}",
                    "check the FLAME files (see README, 'FLAME files')",
                )

    @property
    def n_vertices(self) -> int:
        return int(self.v_template.shape[0])

    def content_hash(self) -> str:
        """sha256 over every array: part of the cache key of FLAME-using stages."""
        h = hashlib.sha256()
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                h.update(f.name.encode())
                h.update(np.ascontiguousarray(value).tobytes())
        for k in sorted(self.masks):
            h.update(k.encode())
            h.update(np.ascontiguousarray(self.masks[k]).tobytes())
        return h.hexdigest()

    def region_vertices(self, *names: str) -> np.ndarray:
        """Union of the named mask regions (missing names are skipped)."""
        parts = [self.masks[n] for n in names if n in self.masks]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)

    def layer(self, n_shape: int = 100, n_expr: int = 50, dtype=torch.float64) -> FlameLayer:
        return FlameLayer(self, n_shape=n_shape, n_expr=n_expr, dtype=dtype)


@dataclass
class FlameParams:
    """Named FLAME parameters, batched (B leading). Frame: FLAME frame, metres, radians."""

    betas: Tensor  # (B, 100) identity coefficients (standard-deviation units)
    expression: Tensor  # (B, 50)
    global_orient: Tensor  # (B, 3) axis-angle about the root joint J0
    neck_pose: Tensor  # (B, 3)
    jaw_pose: Tensor  # (B, 3)
    leye_pose: Tensor  # (B, 3) subject's left eye
    reye_pose: Tensor  # (B, 3)
    transl: Tensor  # (B, 3) metres, added after skinning

    @classmethod
    def zeros(cls, batch: int = 1, n_shape: int = 100, n_expr: int = 50, dtype=torch.float64) -> FlameParams:
        z = lambda n: torch.zeros(batch, n, dtype=dtype)  # noqa: E731
        return cls(z(n_shape), z(n_expr), z(3), z(3), z(3), z(3), z(3), z(3))

    @property
    def full_pose(self) -> Tensor:
        """(B, 15) in FLAME order [global, neck, jaw, leye, reye]."""
        return torch.cat([getattr(self, n) for n in POSE_NAMES], dim=1)

    def to_numpy(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name).detach().cpu().numpy() for f in fields(self)}

    @classmethod
    def from_numpy(cls, d: dict, dtype=torch.float64) -> FlameParams:
        return cls(**{f.name: torch.as_tensor(np.array(d[f.name]), dtype=dtype) for f in fields(cls)})


class FlameLayer(torch.nn.Module):
    """Stateless FLAME forward: buffers only, every parameter an argument (smplx style)."""

    def __init__(self, model: FlameModel, n_shape: int = 100, n_expr: int = 50, dtype=torch.float64):
        super().__init__()
        if model.shapedirs.shape[2] < n_shape or model.exprdirs.shape[2] < n_expr:
            raise FlameFileError(
                "E503",
                f"FLAME model {model.name!r} has fewer than "
                f"{n_shape} identity / {n_expr} expression components",
                "",
            )
        self.n_shape, self.n_expr = n_shape, n_expr
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)  # noqa: E731
        dirs = np.concatenate([model.shapedirs[..., :n_shape], model.exprdirs[..., :n_expr]], axis=2)
        V = model.n_vertices
        self.register_buffer("v_template", t(model.v_template))
        self.register_buffer("shapedirs", t(dirs))
        # smplx layout: (36, 3V), row k = pose feature k, columns vertex-major xyz.
        self.register_buffer("posedirs", t(model.posedirs.reshape(V * 3, 36).T.copy()))
        self.register_buffer("J_regressor", t(model.J_regressor))
        self.register_buffer("weights", t(model.weights))
        self.register_buffer("parents", torch.as_tensor(model.parents, dtype=torch.long))
        self.register_buffer("faces", torch.as_tensor(model.faces, dtype=torch.long))
        self.register_buffer("lmk_faces", torch.as_tensor(model.lmk_faces, dtype=torch.long))
        self.register_buffer("lmk_bary", t(model.lmk_bary))

    def forward(self, p: FlameParams) -> dict[str, Tensor]:
        """Returns ``vertices`` (B, V, 3), ``joints`` (B, 5, 3), ``landmarks`` (B, 68, 3), ``A``."""
        coeffs = torch.cat([p.betas[:, : self.n_shape], p.expression[:, : self.n_expr]], dim=1)
        verts, joints, A = lbs(
            coeffs.to(self.v_template.dtype),
            p.full_pose.to(self.v_template.dtype),
            self.v_template,
            self.shapedirs,
            self.posedirs,
            self.J_regressor,
            self.parents,
            self.weights,
        )
        transl = p.transl.to(verts.dtype)[:, None]
        verts = verts + transl
        joints = joints + transl
        lmks = vertices_to_landmarks(verts, self.faces, self.lmk_faces, self.lmk_bary)
        return {"vertices": verts, "joints": joints, "landmarks": lmks, "A": A}

    def rest_joints(self, betas: Tensor, expression: Tensor | None = None) -> Tensor:
        """(B, 5, 3) joints of the shaped template at zero pose (J0 is the global pivot)."""
        B = betas.shape[0]
        expr = expression if expression is not None else betas.new_zeros(B, self.n_expr)
        coeffs = torch.cat([betas[:, : self.n_shape], expr[:, : self.n_expr]], dim=1)
        v = self.v_template[None] + torch.einsum(
            "bk,vdk->bvd", coeffs.to(self.v_template.dtype), self.shapedirs
        )
        return torch.einsum("jv,bvd->bjd", self.J_regressor, v)
