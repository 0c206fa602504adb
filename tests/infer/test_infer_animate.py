"""``headprep animate``: FLAME semantics of the posed meshes, option / sequence parsing, CLI.

The chin test swaps the trained skinning net C for a closed-form one that returns the FLAME
attributes (weights, pose and expression bases, FLAME6 units) of the nearest vertex of the
zero-identity canonical FLAME6 mesh: a stage-1 model trained for 50 steps on CPU has not
yet learned pronounced jaw weights (largest jaw weight ~0.1), while the test is about what
animate does with the jaw parameter. The zero-pose test uses the trained C.

Tolerances: float32 skinning of O(1) coordinates, SKIN_ATOL = 1e-5 (training units).
"""

import json

import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

import headprep.flame.source as source
from headprep.artifacts import save_npz
from headprep.cli import app
from headprep.errors import StageError
from headprep.geometry.frames import apply
from headprep.infer.animate import animate, animate_meshes, load_sequence, parse_expression, parse_vector
from headprep.infer.avatars import load_model, training_avatar
from headprep.infer.meshes import canonical_avatar, canonical_values, pose_avatar
from headprep.model.config import MeshConfig

MESH = MeshConfig(resolution=48, coarse_resolution=16)
SKIN_ATOL = 1e-5
JAW = 0.5


class NearestFlameSkinning(nn.Module):
    """C(x) = FLAME6 weights / pose / expression bases of the nearest canonical FLAME6 vertex."""

    def __init__(self, flame6):
        super().__init__()
        with torch.no_grad():
            self.register_buffer(
                "verts", flame6.canonical(torch.zeros(1, 100), zero_shape=True)["vertices"][0]
            )
        self.f6 = flame6

    def forward(self, x):
        idx = torch.cdist(x.reshape(-1, 3), self.verts).argmin(1)
        shape = x.shape[:-1]
        f = self.f6
        return (
            f.weights[idx].reshape(*shape, -1),
            f.posedirs_v[idx].reshape(*shape, 36, 3),
            f.exprdirs_v[idx].reshape(*shape, 3, -1),
        )


@pytest.fixture
def flame_skinned(trained):
    lm = load_model(trained.ckpt2, flame=trained.flame, device="cpu")
    lm.model.coarse.deformer.skinning = NearestFlameSkinning(lm.model.coarse.flame6)
    return lm


def test_opening_the_jaw_moves_the_chin_down(flame_skinned):
    lm = flame_skinned
    av = training_avatar(lm, "synth000")
    closed, opened = animate_meshes(lm, av, [{}, {"jaw_pose": np.array([JAW, 0.0, 0.0])}], MESH)
    w = NearestFlameSkinning(lm.model.coarse.flame6)(
        torch.as_tensor(canonical_avatar(lm, av, MESH)[0].vertices, dtype=torch.float32)
    )[0].numpy()
    to_flame = np.linalg.inv(lm.model.coarse.flame6.T_flame_to_train.double().numpy())
    a, b = apply(to_flame, closed.vertices), apply(to_flame, opened.vertices)  # FLAME frame, metres
    jaw, still = w[:, 2] > 0.9, w[:, 2] < 1e-3
    assert jaw.sum() > 20 and still.sum() > 100
    dy = b[jaw, 1] - a[jaw, 1]
    chin = np.argmin(np.where(jaw, a[:, 1] - a[:, 2], np.inf))  # lowest, most forward jaw vertex
    print(f"jaw {JAW} rad: jaw vertices move {dy.mean() * 1000:.1f} mm in y; chin {(b - a)[chin] * 1000} mm")
    assert (dy < 0).mean() > 0.9 and dy.mean() < -0.005  # down, by millimetres
    assert b[chin, 1] < a[chin, 1] - 0.005
    assert np.abs(b[still] - a[still]).max() < 0.002  # only pose correctives move the rest


def test_zero_pose_undoes_the_canonical_jaw(lm2):
    av = training_avatar(lm2, "synth001")
    mesh, canon = canonical_avatar(lm2, av, MESH)
    # the canonical parameters reproduce the canonical mesh
    again = pose_avatar(lm2, av, mesh, canonical_values(lm2))
    np.testing.assert_allclose(again.vertices, mesh.vertices, rtol=0, atol=SKIN_ATOL)
    np.testing.assert_allclose(again.normals, canon.normals, rtol=0, atol=SKIN_ATOL)
    # zero pose: x = (sum_j w_j A_cano_j)^-1 x_c - sum_k f_cano_k P_k, per vertex in float64
    zero = pose_avatar(lm2, av, mesh, {})
    m = lm2.model.coarse
    betas = torch.as_tensor(av.betas)[None]
    with torch.no_grad():
        cano = m.flame6.canonical(betas)
        _, w, P, _ = m.deformer.query(
            torch.as_tensor(mesh.vertices, dtype=torch.float32), betas.expand(len(mesh.vertices), -1)
        )
    A = cano["A"][0].double().numpy()  # (5, 4, 4)
    f = cano["pose_feature"][0].double().numpy()  # (36,)
    w, P = w.double().numpy(), P.double().numpy()
    T = np.einsum("vj,jab->vab", w, A)
    x_h = np.concatenate([mesh.vertices, np.ones((len(mesh.vertices), 1))], 1)
    expect = np.linalg.solve(T, x_h[..., None])[:, :3, 0] - np.einsum("k,vkd->vd", f, P)
    np.testing.assert_allclose(zero.vertices, expect, rtol=0, atol=SKIN_ATOL)
    assert np.abs(zero.vertices - mesh.vertices).max() > 10 * SKIN_ATOL  # the jaw did move back


def test_option_and_sequence_parsing(tmp_path):
    e = parse_expression("0:1.5,3:-1")
    assert e.shape == (50,) and e[0] == 1.5 and e[3] == -1 and np.count_nonzero(e) == 2
    assert parse_vector("0.2", "jaw", True).tolist() == [0.2, 0.0, 0.0]
    assert parse_vector("0.1,0,0.3", "neck").tolist() == [0.1, 0.0, 0.3]
    for bad in (
        lambda: parse_expression("0=1"),
        lambda: parse_expression("60:1"),
        lambda: parse_vector("1,2", "neck"),
    ):
        with pytest.raises(StageError, match="E718"):
            bad()
    save_npz(
        tmp_path / "seq.npz", {"jaw_pose": np.array([[0.1, 0, 0], [0.3, 0, 0]]), "expression": np.ones(50)}
    )
    frames = load_sequence(tmp_path / "seq.npz")
    assert len(frames) == 2 and frames[1]["jaw_pose"][0] == 0.3 and frames[1]["expression"].sum() == 50
    fit_like = tmp_path / "fit"  # a fit-flame cache entry: extra arrays are ignored
    fit_like.mkdir()
    save_npz(fit_like / "artifact.npz", {"jaw_pose": np.array([0.2, 0, 0]), "vertices": np.zeros((5, 3))})
    assert [f["jaw_pose"][0] for f in load_sequence(fit_like)] == [0.2]
    (tmp_path / "seq.json").write_text(
        json.dumps({"frames": [{"neck_pose": [0, 0.1, 0]}, {"jaw_pose": [0.4, 0, 0]}]})
    )
    assert len(load_sequence(tmp_path / "seq.json")) == 2
    save_npz(tmp_path / "bad.npz", {"jaw_pose": np.zeros((2, 3)), "neck_pose": np.zeros((3, 3))})
    with pytest.raises(StageError, match="E718"):
        load_sequence(tmp_path / "bad.npz")
    with pytest.raises(StageError, match="E718"):
        load_sequence(tmp_path / "missing.npz")


def test_animate_writes_frames_and_cli(trained, lm2, tmp_path, monkeypatch):
    av = training_avatar(lm2, "synth000")
    res = animate(lm2, av, [{}, {"jaw_pose": np.array([0.3, 0, 0])}], tmp_path / "a", MESH, size=48)
    assert len(res["frames"]) == 2
    for t in range(2):
        assert (tmp_path / "a" / f"frame_{t:04d}.ply").is_file() and (
            tmp_path / "a" / f"frame_{t:04d}.png"
        ).is_file()
    monkeypatch.setattr(source, "get_flame", lambda cfg: trained.flame)
    save_npz(tmp_path / "seq.npz", {"jaw_pose": np.array([[0.0, 0, 0], [0.2, 0, 0], [0.4, 0, 0]])})
    base = ["animate", "-k", str(trained.ckpt2), "--resolution", "32", "--size", "32"]
    res = CliRunner().invoke(
        app,
        [
            *base,
            "--scan",
            "synth001",
            "--sequence",
            str(tmp_path / "seq.npz"),
            "--expression",
            "0:1",
            "--out",
            str(tmp_path / "c"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "c").glob("frame_*.ply")) == [
        f"frame_{t:04d}.ply" for t in range(3)
    ]
    meta = json.loads((tmp_path / "c" / "animate.json").read_text())
    assert [f["expression"][0] for f in meta["frames"]] == [1.0, 1.0, 1.0]
    res = CliRunner().invoke(app, [*base, "--jaw", "0.2"])  # neither --avatar nor --scan
    assert res.exit_code == 2 and "[E902]" in res.output
    res = CliRunner().invoke(
        app, [*base, "--scan", "synth000", "--expression", "x", "--out", str(tmp_path / "d")]
    )
    assert res.exit_code == 1 and "[E718]" in res.output
