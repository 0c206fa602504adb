"""The stage Outputs' array shapes (jaxtyping annotations, checked by beartype) and their one
save / load (:mod:`headprep.stages.output_io`): a wrong shape is E301 naming the field when an
Output is made, and the E202 of a corrupt entry when it is loaded; so is another version."""

import dataclasses
import json

import numpy as np
import pytest

from headprep.artifacts import load_npz, save_npz
from headprep.cache import Cache, load_output
from headprep.errors import CacheError, ContractError
from headprep.stages import STAGE_ORDER, clean, fit_flame, get_spec, landmarks, render, sample, skin_targets
from headprep.stages.clean_meshlab import Mesh
from headprep.stages.output_io import _array_hints

V, S = 2, 8  # views, image size


def _render() -> render.Output:
    mask = np.zeros((V, S, S), bool)
    mask[:, 2:6, 2:6] = True
    return render.Output(
        scan_id="s",
        unit="mm",
        rgb_lit=np.zeros((V, S, S, 3), np.uint8),
        rgb_unlit=np.full((V, S, S, 3), 7, np.uint8),
        depth=np.where(mask, 900.0, 0.0).astype(np.float32),
        normal=None,
        mask=mask,
        face_id=None,
        bary=None,
        K=np.tile(np.eye(3), (V, 1, 1)),
        c2w=np.tile(np.eye(4), (V, 1, 1)),
        yaw_deg=np.array([0.0, 15.0]),
        pitch_deg=np.zeros(V),
        view_names=("yaw+0", "yaw+15"),
        up="+y",
        forward="+z",
        axes_source="manifest",
    )


def _landmarks() -> landmarks.Output:
    valid = np.zeros(68, bool)
    valid[17:] = True
    bary = np.zeros((68, 3))
    bary[valid] = 1 / 3
    return landmarks.Output(
        scan_id="s",
        unit="mm",
        view_names=("yaw+0", "yaw+15"),
        score=np.array([1.0, np.nan]),
        detected=np.array([True, False]),
        box_source=np.array([1, 0], np.int8),
        box=np.zeros((V, 4), np.int64),
        pts2d=np.zeros((V, 68, 2)),
        K=np.tile(np.eye(3), (V, 1, 1)),
        c2w=np.tile(np.eye(4), (V, 1, 1)),
        lift_ok=np.zeros((V, 68), bool),
        lift_kind=np.zeros((V, 68), np.int8),
        lift_points=np.zeros((V, 68, 3)),
        lmk3d=np.zeros((68, 3)),
        valid=valid,
        spread=np.zeros(68),
        face_ids=np.where(valid, 0, -1).astype(np.int64),
        bary=bary,
        used=np.zeros((68, V), bool),
        weight=np.zeros((68, V)),
        residual2d=np.full((V, 68), np.nan),
        view_angle_deg=np.zeros(V),
        reason=tuple("" if ok else "contour: not lifted" for ok in valid),
        qa_sheet=np.zeros((4, 6, 3), np.uint8),
        m_per_unit=0.001,
    )


def _fit() -> fit_flame.Output:
    errors = {"lmk_rms_mm": 1.0, "s2m_median_mm": 1.0, "s2m_p90_mm": 2.0, "face_coverage": 1.0}
    return fit_flame.Output(
        betas=np.zeros(10),
        expression=np.zeros(5),
        **{k: np.zeros(3) for k in fit_flame.POSE_FIELDS},
        scale=0.001,
        T_scan_to_flame=np.diag([0.001, 0.001, 0.001, 1.0]),
        vertices=np.eye(3),
        faces=np.array([[0, 1, 2]]),
        lmk_residual_mm=np.zeros(68),
        iterations=(1, 2),
        unit_source="declared",
        flags=(),
        plausible=True,
        qa_image=np.zeros((4, 4, 3), np.uint8),
        **errors,
    )


def _sample() -> sample.Output:
    n, m, k = 6, 4, 2
    views = {f"view_{v}": np.zeros((k, S, S, 3), np.uint8) for v in ("rgb", "normal")}
    scalars = dict(face_region="z_half", surface_sampling="vertex", color_source="none")
    return sample.Output(
        occ_points=np.zeros((n, 3), np.float32),
        occ_labels=np.zeros(n, np.uint8),
        occ_winding=None,
        surf_points=np.zeros((m, 3), np.float32),
        surf_normals=np.tile(np.float32([0, 0, 1]), (m, 1)),
        surf_colors=np.zeros((m, 3), np.float32),
        surf_face_ids=np.zeros(m, np.int64),
        view_mask=np.zeros((k, S, S), bool),
        view_yaw=np.zeros(k),
        view_global_orient=np.zeros((k, 3)),
        T_scan_to_train=np.eye(4),
        T_flame_to_train=np.eye(4),
        root_joint=np.zeros(3),
        qa_slice=np.zeros((8, 8), np.float32),
        n_near_face=2,
        n_near_rest=2,
        orientation_sign=1.0,
        inside_threshold=0.5,
        view_extent=1.0,
        **views,
        **scalars,
    )


def _skin() -> skin_targets.Output:
    third = np.full((3, 3), 1 / 3, np.float32)
    return skin_targets.Output(
        occ_face_ids=np.zeros(3, np.int32),
        occ_bary=third,
        occ_dist=np.zeros(3, np.float32),
        surf_face_ids=np.zeros(2, np.int32),
        surf_bary=third[:2],
        surf_dist=np.zeros(2, np.float32),
        flame_name="toy",
        flame_faces_sha256="0" * 64,
        n_flame_faces=1,
    )


def _clean() -> clean.Output:
    mesh = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    return clean.Output(
        scan_id="s",
        changed=True,
        counts=dict.fromkeys(clean.COUNTS, 0) | {"duplicate_faces": 1},
        n_vertices_in=3,
        n_faces_in=2,
        n_faces=1,
        n_faces_working=1,
        mesh=mesh,
    )


MAKE = {
    "clean": _clean,
    "render": _render,
    "landmarks": _landmarks,
    "fit-flame": _fit,
    "sample": _sample,
    "skin-targets": _skin,
}
# stage -> (an array field, a value of the wrong shape or dtype)
WRONG = {
    "render": ("depth", np.zeros((V, S, S + 1), np.float32)),  # another image size than rgb_lit's
    "landmarks": ("lmk3d", np.zeros((60, 3))),
    "fit-flame": ("lmk_residual_mm", np.zeros(67)),
    "sample": ("occ_labels", np.zeros(5, np.uint8)),  # N differs from occ_points'
    "skin-targets": ("occ_dist", np.zeros(3, np.float64)),  # dtype
}


def test_every_array_field_has_a_shape():
    """Every field that holds an array in an Output made here is annotated with a shape
    (clean's arrays are its meshes': Mesh is typed too)."""
    assert list(MAKE) == list(STAGE_ORDER)
    for stage, make in MAKE.items():
        out = make()
        assert type(out) is get_spec(stage).output_cls and out.STAGE == stage
        arrays = {f.name for f in dataclasses.fields(out) if isinstance(getattr(out, f.name), np.ndarray)}
        assert arrays <= set(out.array_fields()), stage
    assert set(_array_hints(Mesh)) == {"vertices", "faces", "uv", "vertex_colors"}


@pytest.mark.parametrize("stage", list(WRONG))
def test_a_wrong_shape_is_E301_naming_the_field(stage):
    out = MAKE[stage]()
    name, bad = WRONG[stage]
    with pytest.raises(ContractError, match=rf"\[E301\] .*Output\.{name}\b") as info:
        dataclasses.replace(out, **{name: bad})
    assert info.value.code == "E301" and name in info.value.message


def test_an_optional_array_is_none_or_of_its_shape():
    out = _render()
    dataclasses.replace(out, normal=np.zeros((V, S, S, 3), np.float16))
    with pytest.raises(ContractError, match="render.Output.normal"):
        dataclasses.replace(out, normal=np.zeros((V, S, S), np.float16))


def test_clean_meshes_are_typed():
    with pytest.raises(ContractError, match=r"clean\.Mesh\.faces"):
        Mesh(np.eye(3), np.array([[0, 1]]))
    with pytest.raises(ContractError, match=r"clean\.Mesh\.uv"):
        Mesh(np.eye(3), np.array([[0, 1, 2]]), uv=np.zeros((4, 2)))


@pytest.mark.parametrize("stage", list(MAKE))
def test_round_trip_and_the_same_bytes_again(stage, tmp_path):
    out = MAKE[stage]()
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
    out.save(tmp_path / "a")
    back = type(out).load(tmp_path / "a")
    back.save(tmp_path / "b")
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "b").iterdir())
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), (stage, name)


# stage -> (an array stored as it is in artifact.npz, a value of the wrong shape)
WRONG_STORED = {
    "render": ("K", np.zeros((V, 3, 4))),
    "landmarks": ("lmk3d", np.zeros((60, 3))),
    "fit-flame": ("transl", np.zeros(4)),
    "sample": ("view_global_orient", np.zeros((2, 4))),
    "skin-targets": ("occ_face_ids", np.zeros(2, np.uint16)),  # N differs from occ_bary's
}


@pytest.mark.parametrize("stage", list(WRONG_STORED))
def test_a_wrong_shape_on_load_is_a_corrupt_entry(stage, tmp_path):
    """An artifact.npz whose array has another shape (as a stage bug would write it, with
    checksums that match) loads as the coded E202 of a corrupt entry, naming the field."""
    cache = Cache(tmp_path / "cache")
    out = MAKE[stage]()
    name, bad = WRONG_STORED[stage]

    def fill(d):
        out.save(d)
        arrays = dict(load_npz(d / "artifact.npz"))
        assert name in arrays
        save_npz(d / "artifact.npz", arrays | {name: bad})

    entry = cache.write(stage, "s", "a" * 64, fill, {})
    with pytest.raises(CacheError) as info:
        load_output(entry, type(out))
    msg = info.value.message
    assert info.value.code == "E202" and "Output." in msg and name in msg and stage in msg


@pytest.mark.parametrize("stage", list(MAKE))
def test_another_version_is_a_corrupt_entry(stage, tmp_path):
    out = MAKE[stage]()
    out.save(tmp_path)
    meta = json.loads((tmp_path / "output.json").read_text())
    meta[type(out).VERSION_KEY] = 99
    (tmp_path / "output.json").write_text(json.dumps(meta))
    with pytest.raises(CacheError, match=r"\[E202\].*version 99") as info:
        type(out).load(tmp_path)
    assert f"headprep {stage} --force" in info.value.hint
