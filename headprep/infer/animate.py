"""``headprep animate``: an avatar deformed to FLAME pose / expression parameters.

The avatar is a generated or fitted ``avatar.npz`` or a training scan's codes. Its
canonical mesh is extracted once and every frame skins it forward
(:func:`headprep.infer.meshes.pose_avatar`): pose and expression from the frame, identity
from the avatar (a frame's ``betas`` are ignored, and so is ``transl``: frames stay
centred). Frames come from

- the command line: ``--jaw 0.2`` (rad about x; or ``a,b,c`` axis-angle), ``--neck``,
  ``--global-orient``, ``--leye``, ``--reye`` (``a,b,c``) and ``--expression 0:1.5,3:-1``
  (component index : value); missing values are zero. Unlike the canonical pose, zero
  means the jaw closed;
- sequence files (:func:`load_sequence`): ``.npz`` or a folder holding ``artifact.npz``
  (e.g. a ``fit-flame`` cache entry: the fitted parameters of a real scan) with FLAME
  parameter arrays of shape (n,) (one frame) or (T, n) (T frames), other keys ignored; or
  ``.json`` as ``{"frames": [{"jaw_pose": [...], ...}, ...]}`` or one such dict. The
  command-line values override each sequence frame's.

Output: ``OUT/frame_TTTT.ply`` (training frame, colours and normals) and
``OUT/frame_TTTT.png`` (front view: unlit colour | normal map) per frame, and
``OUT/animate.json``. Errors: E718 an unreadable sequence, a malformed option, or a frame
value of the wrong length (expression 50, poses 3) or not finite.
"""

import json
from pathlib import Path

import numpy as np

from headprep.artifacts import load_npz, write_json
from headprep.errors import StageError
from headprep.flame.model import POSE_NAMES
from headprep.imaging.qa import write_png
from headprep.infer.avatars import Avatar, LoadedModel
from headprep.infer.meshes import (
    FRAME,
    AvatarMesh,
    canonical_avatar,
    framing,
    pose_avatar,
    render_views,
    write_ply,
)
from headprep.model.config import MeshConfig

PARAM_SIZES = {"expression": 50, **{n: 3 for n in POSE_NAMES}}  # what a frame may set


def _bad(msg: str, hint: str) -> StageError:
    return StageError("E718", msg, hint)


def parse_vector(text: str, name: str, axis_default: bool = False) -> np.ndarray:
    """``"0.2"`` -> (0.2, 0, 0) when ``axis_default`` (rotation about x), ``"a,b,c"`` -> (a, b, c)."""
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise _bad(f"--{name} {text!r}: not numbers", f"e.g. --{name} 0.1,0,0") from exc
    if len(vals) == 1 and axis_default:
        vals += [0.0, 0.0]
    if len(vals) != 3:
        raise _bad(f"--{name} {text!r}: expected 3 comma-separated values", f"e.g. --{name} 0.1,0,0")
    return np.asarray(vals)


def parse_expression(text: str, n: int = 50) -> np.ndarray:
    """``"0:1.5,3:-1"`` -> (n,) with component 0 = 1.5 and 3 = -1."""
    out = np.zeros(n)
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            k, v = part.split(":")
            k, v = int(k), float(v)
        except ValueError as exc:
            raise _bad(
                f"--expression {text!r}: {part!r} is not index:value", "e.g. --expression 0:1.5,3:-1"
            ) from exc
        if not 0 <= k < n:
            raise _bad(f"--expression {text!r}: component {k} outside 0..{n - 1}", "")
        out[k] = v
    return out


def _frames_from_arrays(arrays: dict, source: str) -> list[dict[str, np.ndarray]]:
    named = {k: np.asarray(v, np.float64) for k, v in arrays.items() if k in PARAM_SIZES}
    if not named:
        raise _bad(
            f"sequence {source} holds none of {', '.join(PARAM_SIZES)}", "see 'headprep animate --help'"
        )
    lengths = {k: (1 if v.ndim <= 1 else v.shape[0]) for k, v in named.items()}
    T = max(lengths.values())
    if any(n not in (1, T) for n in lengths.values()):
        raise _bad(f"sequence {source}: parameters have different frame counts {lengths}", "")
    frames = []
    for t in range(T):
        frames.append(
            {k: (v.reshape(-1) if v.ndim <= 1 else v[0 if v.shape[0] == 1 else t]) for k, v in named.items()}
        )
    return frames


def check_frame(frame: dict[str, np.ndarray], where: str = "frame") -> None:
    """E718 unless every named value has its FLAME length (``PARAM_SIZES``) and is finite."""
    for k, v in frame.items():
        if k not in PARAM_SIZES:
            continue
        v = np.asarray(v, np.float64)
        if v.ndim != 1 or len(v) != PARAM_SIZES[k]:
            raise _bad(
                f"{where}: {k} has shape {v.shape}, expected ({PARAM_SIZES[k]},)",
                f"give {k} as {PARAM_SIZES[k]} values per frame (an (n,) or (T, n) array)",
            )
        if not np.isfinite(v).all():
            bad = np.flatnonzero(~np.isfinite(v)).tolist()
            raise _bad(f"{where}: {k} is not finite at component(s) {bad}", "replace NaN / inf values")


def load_sequence(path: str | Path) -> list[dict[str, np.ndarray]]:
    """Frames of named FLAME parameters from an npz / folder / JSON file (module docstring)."""
    path = Path(path)
    if path.is_dir():
        path = path / "artifact.npz"
    if not path.is_file():
        raise _bad(f"sequence file {path} not found", "pass an .npz, a .json or a fit-flame cache folder")
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
            frames = data["frames"] if isinstance(data, dict) and "frames" in data else data
            frames = frames if isinstance(frames, list) else [frames]
            out = [f for fr in frames for f in _frames_from_arrays(fr, str(path))]
        else:
            out = _frames_from_arrays(dict(load_npz(path)), str(path))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise _bad(f"sequence file {path} is unreadable: {exc}", "see 'headprep animate --help'") from exc
    for t, f in enumerate(out):
        check_frame(f, f"sequence {path} frame {t}")
    return out


def cli_frame(jaw=None, neck=None, global_orient=None, leye=None, reye=None, expression=None) -> dict:
    """The command-line overrides as named FLAME values (only the given ones)."""
    out = {}
    for name, text, axis in (
        ("jaw_pose", jaw, True),
        ("neck_pose", neck, False),
        ("global_orient", global_orient, False),
        ("leye_pose", leye, False),
        ("reye_pose", reye, False),
    ):
        if text is not None:
            out[name] = parse_vector(text, name.replace("_pose", "").replace("_", "-"), axis)
    if expression is not None:
        out["expression"] = parse_expression(expression)
    return out


def animate_meshes(
    lm: LoadedModel, av: Avatar, frames: list[dict[str, np.ndarray]], mesh_cfg: MeshConfig
) -> list[AvatarMesh]:
    """One posed mesh per frame (the canonical mesh is extracted once; E718 for a malformed frame)."""
    for t, f in enumerate(frames):
        check_frame(f, f"frame {t}")
    mesh, _ = canonical_avatar(lm, av, mesh_cfg)
    return [pose_avatar(lm, av, mesh, f) for f in frames]


def animate(
    lm: LoadedModel,
    av: Avatar,
    frames: list[dict[str, np.ndarray]],
    out: str | Path,
    mesh_cfg: MeshConfig,
    size: int = 256,
) -> dict:
    """Write ``frame_TTTT.ply`` / ``.png`` for every frame into ``out``; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meshes = animate_meshes(lm, av, frames, mesh_cfg)
    centre, extent = framing(
        np.concatenate([m.vertices for m in meshes]) if meshes else np.zeros((0, 3)), 1.15
    )
    for t, m in enumerate(meshes):  # one framing for the whole sequence: frames do not jitter
        write_ply(out / f"frame_{t:04d}.ply", m)
        write_png(out / f"frame_{t:04d}.png", render_views(m, np.zeros(1), size, centre, extent)[0])
    summary = {
        "checkpoint": str(lm.path),
        "checkpoint_sha256": lm.digest,
        "avatar": av.name,
        "frame": FRAME,
        "frames": [{k: np.asarray(v).tolist() for k, v in f.items()} for f in frames],
        "vertices": len(meshes[0].vertices) if meshes else 0,
    }
    write_json(out / "animate.json", summary)
    return summary
