"""The embedded demo data set: textured head scans made from the stand-in, with their truth.

``build_demo(out)`` writes::

    out/manifest.csv                      scan_id,subject,expression,mesh,texture,unit,...
    out/scans/<id>/<id>.obj|.mtl|.png     textured mesh, millimetres, +y up, face along +z
    out/ground_truth/<id>.npz             true FLAME parameters, mesh and landmarks

Each scan is the stand-in posed with a random identity (betas ~ N(0, 1) for the first 20,
N(0, 0.3) beyond) and expression (N(0, 0.5) for the first 10, N(0, 0.15) beyond; jaw opening
0-0.15 rad; small neck, global and
eye rotations), plus a hair cap, a shoulder block and a mouth interior, per-vertex noise
(0.2 mm) and a few small holes. The scan frame is the FLAME frame times 1000 plus a small
per-scan offset: ``x_scan = T_flame_to_scan @ x_flame`` (mm). The texture is the
astronaut photo warped onto the stand-in's UV layout (:mod:`headprep.demo.texture`).

Ground truth keys: ``betas`` (100,), ``expression`` (50,), ``global_orient``,
``neck_pose``, ``jaw_pose``, ``leye_pose``, ``reye_pose``, ``transl`` (3,) each (FLAME frame,
metres / radians), ``flame_vertices`` (V, 3) and ``landmarks3d`` (68, 3) in the scan frame
(mm, noise-free), ``T_flame_to_scan`` (4, 4) and ``standin_seed`` (int).

Every file is a function of (seed, standin_seed, n_scans) only: the same arguments give
byte-identical files. Errors: E619 dlib model missing, E691 no face on the astronaut photo.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image

from headprep.artifacts import save_npz
from headprep.demo.calibrate import calibrate_landmark_uv
from headprep.demo.parts import hair_cap, head_part, hole_centres, mouth_sac, punch_holes, seam_sources, torso
from headprep.demo.posing import N_BETAS, N_EXPR, pose_standin
from headprep.demo.texture import build_atlas
from headprep.flame.model import FlameModel
from headprep.flame.standin import make_standin
from headprep.scan.load import file_sha256
from headprep.scan.manifest import ScanRow, write_manifest

LOG = logging.getLogger("headprep")

NOISE_MM = 0.2  # per-vertex Gaussian noise (sigma, each axis)
OFFSET_MM = 30.0  # sigma of the per-scan offset of the scan frame
N_HOLES = 5  # small holes per scan (head, neck, ears, scalp and hair)
HOLE_RADIUS_MM = (3.0, 7.0)


def sample_params(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random FLAME parameters of one demo scan (FLAME frame, metres / radians)."""
    betas = np.clip(rng.standard_normal(N_BETAS), -2.0, 2.0)  # identities within 2 sigma
    betas[20:] *= 0.3
    # Expressions, like identities, truncated at 2 sigma (moderate faces; beyond that the
    # stylised texture folds and dlib misreads the face).
    expression = np.clip(rng.standard_normal(N_EXPR), -2.0, 2.0) * 0.15
    expression[:10] = np.clip(rng.standard_normal(10), -2.0, 2.0) * 0.5
    jaw = np.array([rng.uniform(0.0, 0.15), rng.normal(0.0, 0.01), rng.normal(0.0, 0.01)])
    eye = np.array([rng.normal(0.0, 0.05), rng.normal(0.0, 0.05), 0.0])
    return {
        "betas": betas,
        "expression": expression,
        "global_orient": rng.normal(0.0, 0.05, 3),
        "neck_pose": rng.normal(0.0, 0.05, 3),
        "jaw_pose": jaw,
        "leye_pose": eye,
        "reye_pose": eye + rng.normal(0.0, 0.01, 3) * np.array([1.0, 1.0, 0.0]),
        "transl": rng.normal(0.0, 0.005, 3),
    }


def _mm(A: np.ndarray) -> np.ndarray:
    out = A.copy()
    out[..., :3, 3] *= 1000.0
    return out


def _mouth_offset(model: FlameModel, params: dict[str, np.ndarray]) -> np.ndarray:
    """Mean identity + expression displacement (mm) of the inner-lip landmarks' vertices."""
    ids = np.unique(model.faces[model.lmk_faces[60:68]])
    d = np.einsum("vdk,k->vd", model.shapedirs[ids, :, :N_BETAS], params["betas"])
    d += np.einsum("vdk,k->vd", model.exprdirs[ids, :, :N_EXPR], params["expression"])
    return 1000.0 * d.mean(axis=0)


def scan_mesh(
    model: FlameModel,
    params: dict[str, np.ndarray],
    rng: np.random.Generator,
    layer: torch.nn.Module | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Merged demo geometry in the FLAME frame, millimetres.

    Returns:
        (vertices (N, 3) mm, faces (F, 3), atlas uv (N, 2), posed dict of
        :func:`pose_standin`), noise and holes applied.
    """
    posed = pose_standin(model, params, layer)
    head_mm = posed["vertices"] * 1000.0
    lmk_mm = posed["landmarks"] * 1000.0
    A = _mm(posed["A"])
    parts = [
        head_part(model, head_mm),
        hair_cap(model, head_mm),
        mouth_sac(A, _mouth_offset(model, params)),
        torso(A[0]),
    ]
    verts, faces, uvs, start = [], [], [], 0
    for v, f, uv in parts:
        verts.append(v)
        faces.append(f + start)
        uvs.append(uv)
        start += len(v)
    v = np.vstack(verts)
    f = np.vstack(faces)
    uv = np.vstack(uvs)
    # Holes: a few on the head and hair, away from the landmarks.
    centres = hole_centres(model, head_mm, lmk_mm, N_HOLES, rng)
    f = punch_holes(v, f, centres, rng.uniform(*HOLE_RADIUS_MM, size=len(centres)))
    # Noise: the same offset for the seam copies of a vertex (no cracks along the seam).
    n_head = len(parts[0][0])
    noise = rng.normal(0.0, NOISE_MM, v.shape)
    noise[model.n_vertices : n_head] = noise[seam_sources(model)]
    return v + noise, f, uv, posed


def png_bytes(image: np.ndarray) -> bytes:
    """PNG encoding of an (H, W, 3) uint8 image (no metadata, so no timestamps)."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def write_textured_obj(
    path: Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, texture_png: bytes
) -> None:
    """Write ``<stem>.obj``, ``<stem>.mtl`` and ``<stem>.png`` with trimesh's OBJ writer.

    The bytes are deterministic (no header line, fixed digits, PNG without metadata). The
    texture arrives already encoded (every demo scan shares one atlas), so trimesh is given
    a 1x1 stand-in image for the material and the real PNG is written under its name.
    """
    from trimesh.exchange.obj import export_obj

    stem = path.stem
    white, black = (255, 255, 255, 255), (0, 0, 0, 255)
    material = trimesh.visual.material.SimpleMaterial(
        image=Image.new("RGB", (1, 1)), name=stem, diffuse=white, ambient=white, specular=black
    )
    visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
    text, files = export_obj(
        mesh,
        include_normals=False,
        include_color=False,
        include_texture=True,
        return_texture=True,
        mtl_name=f"{stem}.mtl",
        digits=5,
        header=None,
    )
    files[f"{stem}.png"] = texture_png
    path.write_text(text)
    for name, data in sorted(files.items()):
        (path.parent / name).write_bytes(data)


# What ``headprep demo`` writes at the top of its folder (demo_run adds cache, runs, reports).
DEMO_ENTRIES = frozenset(
    {"manifest.csv", "scans", "ground_truth", "cache", "runs", "fit_scan", "report.txt", "report.html"}
)


def _made_by_earlier_demo(out: Path) -> bool:
    """A demo folder from a headprep version without the ``.headprep-out`` marker: only
    demo entries at the top, and a manifest whose every row is tagged ``demo``."""
    import csv

    if not all(p.name in DEMO_ENTRIES for p in out.iterdir()):
        return False
    try:
        with open(out / "manifest.csv", newline="") as fh:
            rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    except (OSError, csv.Error, UnicodeDecodeError):
        return False
    return bool(rows) and all(r.get("tags") == "demo" for r in rows)


def build_demo(
    out: Path, n_scans: int = 6, seed: int = 0, standin_seed: int = 0, *, overwrite: bool = False
) -> Path:
    """Build the demo data set under ``out`` (see the module docstring for the layout).

    Args:
        out: output folder: new, empty, or made by an earlier demo (its demo files are
            overwritten); any other non-empty folder is refused (E905) unless ``overwrite``
            (:func:`headprep.out_folder.claim`; a path that is a file: E906).
        n_scans: number of scans; scan i is the same for any n_scans > i.
        seed: seed of the scans (identity, expression, pose, offset, noise, holes).
        standin_seed: seed of the stand-in model's bases.
        overwrite: write into a folder headprep's demo did not make.

    Returns:
        Path of ``out/manifest.csv``.
    """
    from headprep.out_folder import claim

    out = Path(out)
    claim(out, "demo", overwrite=overwrite, legacy=_made_by_earlier_demo)
    model = make_standin(standin_seed)
    # Where the photo's landmarks are painted: calibrated so that dlib, on a frontal render
    # of the neutral head, finds the true landmarks (headprep.demo.calibrate).
    lmk_uv = calibrate_landmark_uv(standin_seed)
    atlas_png = png_bytes(build_atlas(lmk_uv))
    layer = model.layer(n_shape=N_BETAS, n_expr=N_EXPR)
    (out / "ground_truth").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n_scans):
        sid = f"demo{i:03d}"
        rng = np.random.default_rng(np.random.SeedSequence([seed, i, 0xDE]))
        params = sample_params(rng)
        verts, faces, tex_uv, posed = scan_mesh(model, params, rng, layer)
        offset = rng.normal(0.0, OFFSET_MM, 3)
        T = np.eye(4)
        T[:3, :3] *= 1000.0
        T[:3, 3] = offset
        scan_dir = out / "scans" / sid
        scan_dir.mkdir(parents=True, exist_ok=True)
        mesh_path = scan_dir / f"{sid}.obj"
        write_textured_obj(mesh_path, verts + offset, faces, tex_uv, atlas_png)
        truth = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
        truth["flame_vertices"] = posed["vertices"] * 1000.0 + offset
        truth["landmarks3d"] = posed["landmarks"] * 1000.0 + offset
        truth["T_flame_to_scan"] = T
        truth["standin_seed"] = np.array(standin_seed, dtype=np.int64)
        save_npz(out / "ground_truth" / f"{sid}.npz", truth)
        jaw = float(params["jaw_pose"][0])
        rows.append(
            ScanRow(
                scan_id=sid,
                mesh=f"scans/{sid}/{sid}.obj",
                subject=f"subject{i:03d}",
                expression="mouth_open" if jaw > 0.08 else "mouth_closed",
                texture=f"scans/{sid}/{sid}.png",
                unit="mm",
                split="train",
                sha256=file_sha256(mesh_path),
                tags="demo",
                up="+y",
                forward="+z",
            )
        )
        LOG.debug("demo scan %s: %d vertices, jaw %.3f rad", sid, len(verts), jaw)
    return write_manifest(rows, out / "manifest.csv")
