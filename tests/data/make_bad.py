"""Generate the bad-input corpus (never committed as binaries: run at test time).

``python tests/data/make_bad.py OUT`` writes every case under OUT with a manifest
(``OUT/manifest.csv``) and ``OUT/expected.json``: per scan id, the stage and coded error it
must fail with, or ``"ok"`` with the warning text it must carry (documented graceful
results). The FLAME pickle that tries to execute code is written as ``OUT/flame_evil/``.
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path

import numpy as np
import trimesh

# scan_id -> (mesh file, texture file or "", unit, expectation)
#   expectation: {"stage": <stage>, "code": <code>} or {"stage": <stage>, "ok": <warning substring or "">}


def _head_like(subdiv: int = 3) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=0.1)
    m.vertices *= [0.8, 1.0, 0.9]
    return m


def _textured_obj(root: Path, name: str, mtl_text: str) -> None:
    m = _head_like(2)
    lines = [f"mtllib {name}.mtl", "usemtl skin"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in m.vertices]
    lines += [f"vt {0.5 + x:.6f} {0.5 + y:.6f}" for x, y, _ in m.vertices]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in m.faces]
    (root / f"{name}.obj").write_text("\n".join(lines) + "\n")
    (root / f"{name}.mtl").write_text(mtl_text)


def make_corpus(out: Path, big: bool = False) -> dict:
    out = Path(out)
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    rows, expected = [], {}

    def add(sid, mesh, unit, exp, texture=""):
        rows.append(f"{sid},{mesh},{texture},{unit}")
        expected[sid] = exp

    (data / "empty.obj").write_bytes(b"")
    add("empty", "empty.obj", "m", {"stage": "clean", "code": "E102"})

    text = _head_like(2).export(file_type="obj")
    (data / "truncated.obj").write_text(text[: len(text) // 2].rsplit("\n", 1)[0] + "\nf 1 2")
    add("truncated", "truncated.obj", "m", {"stage": "clean", "code": "E103"})

    (data / "garbage.obj").write_bytes(
        np.random.default_rng(7).integers(0, 256, 65536, dtype=np.uint8).tobytes()
    )
    add("garbage", "garbage.obj", "m", {"stage": "clean", "code": "E103"})

    m = _head_like(2)
    v = m.vertices.copy()
    v[5] = [np.nan, 0, 0]
    v[9] = [np.inf, 0, 0]
    trimesh.Trimesh(v, m.faces, process=False).export(data / "nan_inf.ply")
    add("nan_inf", "nan_inf.ply", "m", {"stage": "clean", "code": "E104"})

    (data / "past_end.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 17\n")
    add("past_end", "past_end.obj", "m", {"stage": "clean", "code": "E105"})

    (data / "zero_area.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n")
    add("zero_area", "zero_area.obj", "m", {"stage": "clean", "code": "E106"})

    (data / "single_triangle.obj").write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n")
    add("single_triangle", "single_triangle.obj", "m", {"stage": "landmarks", "code": "E611"})

    big_head = _head_like(3)
    big_head.vertices *= 1e6  # metres written as if they were micrometres: 1e6 too large
    big_head.export(data / "too_large.ply")
    # Framing comes from the geometry, not the stated unit (issue 12): a head 1e6 too large
    # renders whole; this faceless head-like blob then has no face (a real face would be
    # found and its unit flagged unit_disagrees, tests/fit/test_units_auto.py).
    add("too_large", "too_large.ply", "m", {"stage": "landmarks", "code": "E611"})

    (data / "not_image.png").write_bytes(b"definitely not a PNG")
    _textured_obj(data, "bad_texture", "newmtl skin\nmap_Kd not_image.png\n")
    add("bad_texture", "bad_texture.obj", "m", {"stage": "render", "ok": "untextured"})

    (out / "secret.png").write_bytes(b"outside the root")
    _textured_obj(data, "mtl_outside", "newmtl skin\nmap_Kd ../secret.png\n")
    add("mtl_outside", "mtl_outside.obj", "m", {"stage": "render", "ok": "outside the dataset root"})

    trimesh.creation.box(extents=(0.3, 0.2, 0.1)).export(data / "not_a_head.obj")
    add("not_a_head", "not_a_head.obj", "m", {"stage": "landmarks", "code": "E611"})

    if big:  # 5M faces: loads and renders (slow)
        s = trimesh.creation.icosphere(subdivisions=9, radius=0.1)  # 5,242,880 faces
        s.export(data / "five_million.ply")
        add("five_million", "five_million.ply", "m", {"stage": "landmarks", "code": "E611"})

    (data / "manifest.csv").write_text("scan_id,mesh,texture,unit\n" + "\n".join(rows) + "\n")
    (out / "expected.json").write_text(json.dumps(expected, indent=2, sort_keys=True))
    _evil_flame(out / "flame_evil")
    return expected


class _Evil:
    """Pickles to ``os.system(<touch marker>)``: loading it must never run it."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def _evil_flame(d: Path) -> None:
    d.mkdir(parents=True, exist_ok=True)
    payload = {"v_template": np.zeros((10, 3)), "f": _Evil(str(d / "PWNED"))}
    with open(d / "generic_model.pkl", "wb") as fh:
        pickle.dump(payload, fh, protocol=2)
    # a harmless embedding beside it, so the loader gets as far as the model pickle
    emb = {"lmk_face_idx": np.zeros(68, dtype=np.uint32), "lmk_b_coords": np.full((68, 3), 1 / 3)}
    with open(d / "flame_static_embedding_68.pkl", "wb") as fh:
        pickle.dump(emb, fh, protocol=2)


if __name__ == "__main__":
    make_corpus(Path(sys.argv[1]), big="--big" in sys.argv)
