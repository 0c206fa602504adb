"""``headprep generate``: new heads (or an interpolation between two training scans) from a model.

For each avatar (:func:`headprep.infer.avatars.sample_avatars`, or
:func:`~headprep.infer.avatars.interpolate` between two training scans' codes and
identities, endpoints included) this writes ``OUT/<name>/``:

- ``avatar.npz``: z_shape, z_detail, z_color, betas (what ``headprep animate --avatar`` reads);
- ``mesh.ply``: the canonical mesh with vertex colours and normals (training frame);
- ``turntable_KK.png``: ``views`` yaw steps of 360 / views degrees, unlit colour | normal map;

and ``OUT/generate.json`` (checkpoint, its sha256, settings, frame, per avatar the mesh
size). The same checkpoint, seed and settings give byte-identical meshes.
"""

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from headprep.artifacts import write_json
from headprep.imaging.qa import write_png
from headprep.infer.avatars import Avatar, LoadedModel, interpolate, sample_avatars, training_avatar
from headprep.infer.meshes import FRAME, canonical_avatar, render_views, write_ply
from headprep.model.config import MeshConfig

log = logging.getLogger("headprep")


@dataclass(frozen=True)
class GenerateSettings:
    """What ``generate`` makes.

    Attributes:
        n: avatars to sample (ignored with ``interpolate``).
        seed: sampling seed.
        scale: multiplies the codes' spread around their mean.
        sigma: std of N(0, sigma^2) codes when the model has fewer than ``min_codes`` scans.
        min_codes: fewest training scans for the fitted Gaussian.
        interpolate: two training scan ids (or rows) to interpolate between, or None.
        steps: interpolation steps (endpoints included).
        mesh: extraction settings.
        views: turntable images per avatar (0: none).
        size: image height in pixels.
    """

    n: int = 4
    seed: int = 0
    scale: float = 1.0
    sigma: float = 0.5
    min_codes: int = 2
    interpolate: tuple[str, str] | None = None
    steps: int = 5
    mesh: MeshConfig = MeshConfig()
    views: int = 8
    size: int = 256


def avatars_for(lm: LoadedModel, s: GenerateSettings) -> list[Avatar]:
    if s.interpolate is not None:
        a, b = (training_avatar(lm, x) for x in s.interpolate)
        return interpolate(a, b, s.steps)
    return sample_avatars(lm, s.n, s.seed, s.scale, s.min_codes, s.sigma)


def write_avatar(lm: LoadedModel, av: Avatar, out: Path, s: GenerateSettings) -> dict:
    """Mesh, PNGs and avatar.npz of one avatar into ``out`` (created); returns its summary."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    mesh, colored = canonical_avatar(lm, av, s.mesh)
    av.save(out / "avatar.npz")
    write_ply(out / "mesh.ply", colored)
    yaws = 2.0 * np.pi * np.arange(s.views) / max(s.views, 1)
    for k, img in enumerate(render_views(colored, yaws, size=s.size)):
        write_png(out / f"turntable_{k:02d}.png", img)
    return {
        "name": av.name,
        "vertices": len(mesh.vertices),
        "faces": len(mesh.faces),
        "grid_evaluations": mesh.grid.n_evaluated,
        "seconds": round(time.perf_counter() - t0, 3),
    }


def generate(lm: LoadedModel, s: GenerateSettings, out: str | Path) -> dict:
    """Write every avatar of ``s`` under ``out``; returns the summary also written to generate.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not lm.has_fine:
        log.warning("checkpoint %s has no stage-2 networks: grey meshes with geometric normals", lm.path)
    items = [write_avatar(lm, av, out / av.name, s) for av in avatars_for(lm, s)]
    summary = {
        "checkpoint": str(lm.path),
        "checkpoint_sha256": lm.digest,
        "stage": lm.stage,
        "mode": "interpolate" if s.interpolate else "sample",
        "interpolate": list(s.interpolate) if s.interpolate else None,
        "seed": s.seed,
        "scale": s.scale,
        "mesh": s.mesh.model_dump(mode="json"),
        "frame": FRAME,
        "T_flame_to_train": lm.model.coarse.flame6.T_flame_to_train.cpu().double().numpy(),
        "avatars": items,
    }
    write_json(out / "generate.json", summary)
    return summary
