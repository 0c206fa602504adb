"""The stand-in posed for the demo: the FLAME forward pass every demo scan (and the texture
calibration's neutral head) is built from, with the demo's parameter sizes."""

from __future__ import annotations

import numpy as np
import torch

from headprep.flame.model import FlameModel, FlameParams

N_BETAS = 100
N_EXPR = 50


def pose_standin(
    model: FlameModel, params: dict[str, np.ndarray], layer: torch.nn.Module | None = None
) -> dict[str, np.ndarray]:
    """FLAME forward pass in float64: ``vertices`` (V, 3) m, ``landmarks`` (68, 3) m,
    ``A`` (5, 4, 4) posed joint transforms (translation in m, ``transl`` included).

    ``layer`` is ``model.layer(100, 50)`` when given (saves rebuilding it per scan)."""
    layer = layer if layer is not None else model.layer(n_shape=N_BETAS, n_expr=N_EXPR)
    p = FlameParams.from_numpy({k: np.asarray(v)[None] for k, v in params.items()})
    with torch.no_grad():
        out = layer(p)
    A = out["A"][0].numpy().copy()
    A[:, :3, 3] += params["transl"]
    return {"vertices": out["vertices"][0].numpy(), "landmarks": out["landmarks"][0].numpy(), "A": A}
