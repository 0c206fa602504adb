"""Objective switches (issue 17 item 1): each switch changes exactly its loss term, and that
term equals a hand computation on a tiny batch.

Stage 1: a tiny GANHead (random FLAME-format model, parameters and shape codes perturbed so
that D is not the identity and C not uniform) on 2 synthetic scans x 32 points; every third
point's root is dropped (its logit set to -1000), so the root rules matter. Stage 2: a tiny
GANHeadFull on a hand-made batch (6 surface samples, 5 view pixels per scan, some pixels
unsupervised, one scan's first samples without a root). For each switch the paper value and
the reference-code value give loss dicts whose keys are equal everywhere except the term(s)
the table names (and the total, which moves by the term's weight times its change).

Hand computations are written from the definitions (BCE = softplus(l) - y l, brute-force
nearest vertex, explicit per-scan loops) rather than through the loss module's helpers.
Tolerances: TOL.f32 scaled by the term's magnitude (the all-points BCE holds 1000s).
"""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.testing import assert_close

from headprep.flame.model import FlameParams
from headprep.model import losses
from headprep.model.batch import Stage2Batch
from headprep.model.config import ModelConfig
from headprep.model.ganhead import NO_ROOT_LOGIT, GANHead, OutputKey
from headprep.model.ganhead_full import GANHeadFull, with_orient
from headprep.model.objective import STAGE1, STAGE1_SWITCHES, STAGE2, STAGE2_SWITCHES
from headprep.tolerances import TOL
from headprep.train.dataset import FLAME_SIZES, Stage1Dataset, collate
from headprep.train.run_config import Stage1RunConfig, load_train_config
from headprep.train.stage1_config import TrainConfig
from headprep.train.stage2_config import Stage2Config
from headprep.train.synthetic import synthetic_scans

REPO = Path(__file__).resolve().parents[2]
B = 2
V, C, K = OutputKey.VALID, OutputKey.CANONICAL, OutputKey.NEUTRAL


def perturb(module: torch.nn.Module, seed: int, scale: float = 0.05) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))


def tol(x: torch.Tensor) -> float:
    return TOL.f32 * max(1.0, float(x.detach().abs()))


def check_only(
    base: dict, alt: dict, changed: set[str], weights: dict[str, float], metrics: frozenset = frozenset()
) -> None:
    """Equal keys; every value but ``changed``, the total and the logged ``metrics`` of the
    switched rule bitwise equal; the total moves by sum(weight x change)."""
    assert base.keys() == alt.keys()
    for k in base.keys() - changed - {"loss"} - metrics:
        assert torch.equal(base[k], alt[k]), k
    for k in changed:
        assert not torch.equal(base[k], alt[k]), f"{k} did not change"
    moved = sum((weights[k] * (alt[k] - base[k]) for k in changed), torch.zeros(()))
    assert_close(alt["loss"] - base["loss"], moved, rtol=0, atol=tol(alt["loss"]))


# ---------------------------------------------------------------------------------------- stage 1


@pytest.fixture(scope="module")
def s1(rflame):
    scans = synthetic_scans(rflame, B, seed=0, n_near=400, n_uniform=200, n_surface=64, with_nn=False)
    cfg = TrainConfig.tiny()
    torch.manual_seed(0)
    model = GANHead(ModelConfig.tiny(), rflame, B, cfg)
    perturb(model, 1)
    ds = Stage1Dataset.from_scans(scans, 24, 8)
    batch = collate([ds[(i, 100 + i)] for i in range(B)]).to("cpu")
    record = []
    inner = model.get_outputs

    def get_outputs(points, cond, vol):  # every third point loses its root
        out = dict(inner(points, cond, vol))
        drop = torch.zeros_like(out[V])
        drop[:, ::3] = True
        out[V] = out[V] & ~drop
        out[OutputKey.LOGITS] = out[OutputKey.LOGITS].masked_fill(drop, NO_ROOT_LOGIT)
        record.append(out)
        return out

    model.get_outputs = get_outputs
    return model, batch, cfg, record


def loss1(s1, pretrain: bool = True, **switch):
    model, batch, cfg, record = s1
    sw = dataclasses.replace(STAGE1["paper"], **switch)
    out = model.get_loss_dict(batch, pretrain=pretrain, precomputed_targets=False, switches=sw)
    return out, record[-1]


def weights1(cfg: TrainConfig) -> dict[str, float]:
    return {"occ": cfg.lambda_occ, "flame": cfg.lambda_flame, "bone_occ": cfg.lambda_bone_occ}


def test_fixture_has_points_with_and_without_roots(s1):
    _, out = loss1(s1, pretrain=False)
    frac = out[V].float().mean()
    assert 0.3 < frac < 0.67, frac  # a third dropped, most of the rest converged


def hand_occ(out: dict, labels: torch.Tensor, average: str) -> torch.Tensor:
    logit = out[OutputKey.LOGITS]
    bce = F.softplus(logit) - labels * logit
    if average == "all_points":
        return bce.sum() / bce.numel()
    return torch.stack([bce[b][out[V][b]].mean() for b in range(B)]).mean()


def test_occ_average(s1):
    base, out = loss1(s1)
    alt, out2 = loss1(s1, occ_average="all_points")
    check_only(base, alt, {"occ"}, weights1(s1[2]))
    labels = s1[1].labels
    assert_close(base["occ"], hand_occ(out, labels, "rooted_per_scan"), rtol=0, atol=tol(base["occ"]))
    assert_close(alt["occ"], hand_occ(out2, labels, "all_points"), rtol=0, atol=tol(alt["occ"]))
    assert alt["occ"] > 100  # the inside points without a root: BCE 1000 each


def hand_flame(model: GANHead, out: dict, batch, cfg: TrainConfig, query: str, pooled: bool, x_n=None):
    """The FLAME term from its definition: brute-force nearest vertex of the shaped canonical mesh."""
    f6 = model.flame6
    verts = f6.canonical(f6.skin_cond(batch.flame).betas)["vertices"]
    q = out[C if query == "canonical" else K].detach()
    w, P, E = model.deformer.skinning(out[K].detach() if x_n is None else x_n)
    num, den = [], []
    for b in range(B):
        d2 = ((q[b][:, None, :] - verts[b][None, :, :]) ** 2).sum(-1)
        dmin, idx = d2.min(dim=1)
        m = dmin < cfg.flame_max_sq_dist
        if not pooled:
            m = m & out[V][b]
        err = (
            cfg.flame_weight_w * (w[b] - f6.weights[idx]).square().sum(-1)
            + cfg.flame_weight_pose * (P[b] - f6.posedirs_v[idx]).square().flatten(1).sum(-1)
            + cfg.flame_weight_expr * (E[b] - f6.exprdirs_v[idx]).square().flatten(1).sum(-1)
        )
        num.append(err[m].sum())
        den.append(m.sum())
    if pooled:
        return sum(num) / max(int(sum(den)), 1)
    return torch.stack([n / max(int(d), 1) for n, d in zip(num, den)]).mean()


def test_flame_nn_points(s1):
    model, batch, cfg, _ = s1
    base, out = loss1(s1)
    alt, out2 = loss1(s1, flame_nn_points="neutral")
    check_only(base, alt, {"flame"}, weights1(cfg), metrics=frozenset({"frac_flame"}))  # near other points
    assert_close(
        base["flame"], hand_flame(model, out, batch, cfg, "canonical", False), rtol=0, atol=tol(base["flame"])
    )
    assert_close(
        alt["flame"], hand_flame(model, out2, batch, cfg, "neutral", False), rtol=0, atol=tol(alt["flame"])
    )


def test_flame_average(s1):
    model, batch, cfg, _ = s1
    base, _ = loss1(s1)
    alt, out2 = loss1(s1, flame_average="near_pooled")
    check_only(base, alt, {"flame"}, weights1(cfg))
    assert_close(
        alt["flame"], hand_flame(model, out2, batch, cfg, "canonical", True), rtol=0, atol=tol(alt["flame"])
    )


def test_flame_grad(s1):
    """Same values everywhere; the FLAME term reaches D (the shape-removal net) only with 'deformer',
    and its gradient there is that of the hand expression with x_n not detached."""
    model, batch, cfg, _ = s1
    d_params = list(model.deformer.shape_removal.parameters())
    base, _ = loss1(s1)
    alt, out2 = loss1(s1, flame_grad="deformer")
    check_only(base, alt, set(), weights1(cfg))
    g0 = torch.autograd.grad(base["flame"], d_params, allow_unused=True)
    assert all(g is None for g in g0)
    g1 = torch.autograd.grad(alt["flame"], d_params, retain_graph=True)
    hand = hand_flame(model, out2, batch, cfg, "canonical", False, x_n=out2[K])
    g_hand = torch.autograd.grad(hand, d_params)
    assert max(float(g.abs().max()) for g in g1) > 1e-6
    for a, h in zip(g1, g_hand):
        assert_close(a, h, rtol=0, atol=TOL.f32 * max(1.0, float(h.abs().max())))


def _joints0(model: GANHead, batch) -> torch.Tensor:
    f6 = model.flame6
    return f6.canonical(f6.skin_cond(batch.flame).betas, zero_shape=True)["joints"]


def test_bone_occ_points(s1):
    model, batch, cfg, _ = s1
    base, _ = loss1(s1)
    alt, _ = loss1(s1, bone_occ_points="through_shape_removal")
    check_only(base, alt, {"bone_occ"}, weights1(cfg))
    gens = lambda: [torch.Generator().manual_seed(int(s)) for s in batch.item_seeds]  # noqa: E731
    parents = model.flame6.layer.parents
    vol = model.volume(batch.index)
    betas = model.flame6.skin_cond(batch.flame).betas
    for value, got in (("neutral", base), ("through_shape_removal", alt)):
        pts = losses.bone_points(_joints0(model, batch), parents, cfg.bone_points, cfg.bone_jitter, gens())
        if value == "through_shape_removal":
            pts = model.deformer.shape_removal(pts, betas[:, None])  # D with each scan's identity
        logit = model.neutral_logits(pts, vol)[0]
        hand = F.softplus(-logit).mean()  # BCE with target 1
        assert_close(got["bone_occ"], hand, rtol=0, atol=tol(hand))


def test_joint_weight_points(s1):
    model, batch, cfg, _ = s1
    base, _ = loss1(s1)
    alt, _ = loss1(s1, joint_weight_points="child_joints")
    check_only(base, alt, {"bone_w"}, {"bone_w": cfg.lambda_bone_w})
    joints = _joints0(model, batch)
    parents = [int(p) for p in model.flame6.layer.parents]
    J = joints.shape[1]
    for value, got in (("midpoints", base), ("child_joints", alt)):
        pts, tgt = [], []
        for j in range(J):  # each joint: its own bone
            pts.append(joints[:, j])
            tgt.append(F.one_hot(torch.tensor(j), J).float())
        for j in range(1, J):  # each bone: its parent, at the midpoint or at the child joint
            at = joints[:, j] if value == "child_joints" else 0.5 * (joints[:, j] + joints[:, parents[j]])
            pts.append(at)
            tgt.append(F.one_hot(torch.tensor(parents[j]), J).float())
        w = model.deformer.skinning(torch.stack(pts, 1))[0]
        hand = (w - torch.stack(tgt)[None]).square().mean()
        assert_close(got["bone_w"], hand, rtol=0, atol=tol(hand))


def test_shape_reg_count(s1):
    model, batch, cfg, _ = s1
    base, _ = loss1(s1)
    alt, _ = loss1(s1, shape_reg_count=2)
    for k in base:
        if k != "loss":
            assert torch.equal(base[k], alt[k]), k
    reg = model.z_shape(batch.index).square().mean()
    assert float(reg.detach()) > 0
    assert_close(base["reg"], reg, rtol=0, atol=TOL.f32)
    assert_close(alt["loss"] - base["loss"], cfg.lambda_reg * reg, rtol=0, atol=tol(alt["loss"]))


# ---------------------------------------------------------------------------------------- stage 2


@pytest.fixture(scope="module")
def s2(rflame):
    torch.manual_seed(0)
    mcfg = ModelConfig.tiny()
    tc, cfg2 = TrainConfig.tiny(), Stage2Config.tiny()
    models = {}
    for orient in (False, True):
        m = mcfg.model_copy(update={"texture": mcfg.texture.model_copy(update={"global_orient": orient})})
        models[orient] = GANHeadFull(m, rflame, B, tc, cfg2)
    perturb(models[False], 2)
    models[True].load_state_dict(models[False].state_dict())
    for m in models.values():
        m.freeze_coarse()
        m.train()
    rng = np.random.default_rng(5)
    scans = synthetic_scans(rflame, B, seed=3, n_near=50, n_uniform=50, n_surface=40, with_nn=False)
    pick = rng.choice(40, size=6, replace=False)
    f6 = models[False].coarse.flame6
    flame = FlameParams(**{k: torch.tensor(np.stack([s.flame[k] for s in scans])) for k in FLAME_SIZES})
    cano = f6.canonical(torch.tensor(np.stack([s.flame["betas"] for s in scans]), dtype=torch.float32))
    px = cano["vertices"][:, rng.choice(cano["vertices"].shape[1], size=5, replace=False)]
    nrm = torch.tensor(rng.normal(size=(B, 5, 3)), dtype=torch.float32)
    colors = torch.stack([torch.from_numpy(s.surface_colors[pick]) for s in scans])
    batch = Stage2Batch(
        index=torch.arange(B),
        flame=flame,
        surf_points=torch.stack([torch.from_numpy(s.surface_points[pick]) for s in scans]),
        surf_normals=torch.stack([torch.from_numpy(s.surface_normals[pick]) for s in scans]),
        surf_colors=colors,
        view_orient=torch.tensor(rng.normal(0, 0.5, (B, 3))),
        pix_canonical=px,
        pix_rgb=torch.tensor(rng.uniform(0, 1, (B, 5, 3)), dtype=torch.float32),
        pix_normal=nrm / nrm.norm(dim=-1, keepdim=True),
        pix_weight=torch.tensor([[1, 1, 1, 0, 0], [1, 0, 1, 1, 1]], dtype=torch.float32),
        pix_coverage=torch.tensor([0.3, 0.45]),
        surf_color_range=torch.tensor(
            [[float(s.surface_colors.min()), float(s.surface_colors.max())] for s in scans]
        ),
    ).to("cpu")
    inner = models[False].coarse.get_outputs

    def get_outputs(points, cond, vol):  # scan 0's first two samples lose their root
        out = dict(inner(points, cond, vol))
        drop = torch.zeros_like(out[V])
        drop[0, :2] = True
        out[V] = out[V] & ~drop
        return out

    for m in models.values():
        m.coarse.get_outputs = get_outputs
    return models, batch, cfg2


def loss2(s2, orient: bool = False, **switch):
    models, batch, cfg = s2
    sw = dataclasses.replace(STAGE2["paper"], texture_global_orient=orient, **switch)
    return models[orient].get_loss_dict(batch, switches=sw)


def weights2(cfg: Stage2Config) -> dict[str, float]:
    return {
        "rgb_2d": cfg.lambda_rgb_2d,
        "normal_2d": cfg.lambda_normal_2d,
        "color_3d": cfg.lambda_color_3d,
        "normal_3d": cfg.lambda_normal_3d,
    }


def fields2(model: GANHeadFull, batch, orient: bool) -> dict:
    """Per-sample errors of the four terms (from the model's public fields; no averaging)."""
    f6 = model.coarse.flame6
    betas = batch.flame.betas
    vol = model.coarse.volume(batch.index)
    z_d, z_c = model.z_detail(batch.index), model.z_color(batch.index)

    def thetas(
        p,
    ):  # the texture condition by hand: pose 15 (global rotation zeroed unless orient) + expression
        pose = torch.cat([p.global_orient * orient, p.neck_pose, p.jaw_pose, p.leye_pose, p.reye_pose], -1)
        return torch.cat([pose, p.expression], -1)

    cond = f6.skin_cond(batch.flame)
    with torch.no_grad():
        out = model.coarse.get_outputs(batch.surf_points, cond, vol)
    f = model.canonical_fields(out[C], betas, vol, z_d, z_c, thetas(batch.flame))
    cos = (model.posed_normals(f["normal"], out[C], cond) * batch.surf_normals).sum(-1)
    view = with_orient(batch.flame, batch.view_orient)
    img = model.canonical_fields(batch.pix_canonical, betas, vol, z_d, z_c, thetas(view))
    n_img = model.posed_normals(img["normal"], batch.pix_canonical, f6.skin_cond(view))
    return {
        "valid": out[V],
        "normal_3d": 1.0 - cos,
        "color_pred": f["color"],
        "normal_2d": (n_img - batch.pix_normal).square().mean(-1),
        "rgb_2d": (img["color"] - (2 * batch.pix_rgb - 1)).square().mean(-1),
    }


def test_stage2_fixture_has_unrooted_samples(s2):
    models, batch, _ = s2
    valid = fields2(models[False], batch, False)["valid"]
    assert not valid.all() and valid.any()


def test_image_average(s2):
    models, batch, cfg = s2
    base = loss2(s2)
    alt = loss2(s2, image_average="whole_image")
    check_only(base, alt, {"rgb_2d", "normal_2d"}, weights2(cfg))
    e = fields2(models[False], batch, False)
    w = batch.pix_weight > 0
    for k in ("rgb_2d", "normal_2d"):
        supervised = e[k][w].mean()  # pooled over the batch's supervised pixels
        whole = torch.stack([batch.pix_coverage[b] * e[k][b][w[b]].mean() for b in range(B)]).mean()
        assert_close(base[k], supervised, rtol=0, atol=tol(supervised))
        assert_close(alt[k], whole, rtol=0, atol=tol(whole))


def test_surface_average(s2):
    models, batch, cfg = s2
    base = loss2(s2)
    alt = loss2(s2, surface_average="all_points")
    check_only(base, alt, {"normal_3d", "color_3d"}, weights2(cfg))
    e = fields2(models[False], batch, False)
    valid = e["valid"]
    col = (e["color_pred"] - (2 * batch.surf_colors - 1)).square().sum(-1)
    assert_close(base["normal_3d"], e["normal_3d"][valid].mean(), rtol=0, atol=TOL.f32)
    assert_close(alt["normal_3d"], e["normal_3d"].mean(), rtol=0, atol=TOL.f32)
    assert_close(base["color_3d"], col[valid].mean(), rtol=0, atol=tol(col.mean()))
    assert_close(alt["color_3d"], col.mean(), rtol=0, atol=tol(col.mean()))


def test_surface_color_norm(s2):
    models, batch, cfg = s2
    base = loss2(s2)
    alt = loss2(s2, surface_color_norm="minmax_per_scan")
    check_only(base, alt, {"color_3d"}, weights2(cfg))
    e = fields2(models[False], batch, False)
    rows = []
    for b in range(B):  # per scan: (c - min) / (max - min) over all channels, then to [-1, 1]
        lo, hi = batch.surf_color_range[b]
        target = 2 * (batch.surf_colors[b] - lo) / (hi - lo) - 1
        rows.append((e["color_pred"][b] - target).square().sum(-1))
    hand = torch.stack(rows)[e["valid"]].mean()
    assert_close(alt["color_3d"], hand, rtol=0, atol=tol(hand))


def test_texture_global_orient(s2):
    """T's input: only the colour terms change (the normals do not see T)."""
    models, batch, cfg = s2
    base = loss2(s2)
    alt = loss2(s2, orient=True)
    check_only(base, alt, {"rgb_2d", "color_3d"}, weights2(cfg))
    e = fields2(models[True], batch, True)
    w = batch.pix_weight > 0
    col = (e["color_pred"] - (2 * batch.surf_colors - 1)).square().sum(-1)
    assert_close(alt["rgb_2d"], e["rgb_2d"][w].mean(), rtol=0, atol=tol(alt["rgb_2d"]))
    assert_close(alt["color_3d"], col[e["valid"]].mean(), rtol=0, atol=tol(alt["color_3d"]))


# ---------------------------------------------------------------------------------------- configs


def test_objective_sets_every_unset_switch_and_explicit_ones_win():
    for obj in ("paper", "reference-code"):
        cfg = load_train_config(
            REPO / "pipelines" / "train_tiny.toml", [f"train.objective={obj}", f"stage2.objective={obj}"]
        )
        assert cfg.train.switches() == STAGE1[obj]
        assert cfg.resolved().model.texture.global_orient is STAGE2[obj].texture_global_orient
        assert cfg.stage2.switches(cfg.resolved().model.texture.global_orient) == STAGE2[obj]
    cfg = load_train_config(None, ["train.objective=reference-code", "train.occ_average=rooted_per_scan"])
    assert cfg.train.switches() == dataclasses.replace(
        STAGE1["reference-code"], occ_average="rooted_per_scan"
    )
    cfg = load_train_config(None, ["stage2.objective=reference-code", "model.texture.global_orient=false"])
    assert cfg.resolved().model.texture.global_orient is False
    # the default everywhere is the paper objective
    assert TrainConfig().switches() == STAGE1["paper"] and Stage2Config().switches() == STAGE2["paper"]
    assert Stage1RunConfig().resolved().model.texture.global_orient is False
    assert Stage1RunConfig.tiny().resolved().model.texture.global_orient is False


def test_reference_code_toml_sets_every_switch():
    text = (REPO / "pipelines" / "train_reference_code.toml").read_text()
    cfg = load_train_config(REPO / "pipelines" / "train_reference_code.toml")
    assert cfg.train.objective == "reference-code" and cfg.stage2.objective == "reference-code"
    for name in STAGE1_SWITCHES:
        assert re.search(rf"^{name} = ", text, re.M), name
        assert getattr(cfg.train, name) == getattr(STAGE1["reference-code"], name)
    for name in STAGE2_SWITCHES:
        key = "global_orient" if name == "texture_global_orient" else name
        assert re.search(rf"^{key} = ", text, re.M), name
    assert cfg.model.texture.global_orient is True
    assert cfg.stage2.switches(cfg.model.texture.global_orient) == STAGE2["reference-code"]
    assert cfg.train.precision == "fp32"
    ref = load_train_config(REPO / "pipelines" / "train_reference.toml")
    assert ref.model == cfg.model.model_copy(update={"texture": ref.model.texture}) and ref.flame == cfg.flame


def _table_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^\| `([a-z0-9_.]+)` \|", line)
        if m:
            rows[m.group(1)] = [c.strip() for c in line.strip().strip("|").split("|")]
    return rows


@pytest.mark.parametrize("where", ["losses", "README"])
def test_switch_table_matches_the_code(where):
    """One row per switch, in the loss module's docstring and in the README; the code and default
    columns name the reference-code and paper values."""
    text = losses.__doc__ if where == "losses" else (REPO / "README.md").read_text()
    rows = _table_rows(text)
    want = {f"train.{n}": (STAGE1["paper"], STAGE1["reference-code"], n) for n in STAGE1_SWITCHES}
    for n in STAGE2_SWITCHES:
        key = "model.texture.global_orient" if n == "texture_global_orient" else f"stage2.{n}"
        want[key] = (STAGE2["paper"], STAGE2["reference-code"], n)
    assert set(rows) == set(want)
    for key, (paper, ref, n) in want.items():
        fmt = lambda v: f"`{str(v).lower() if isinstance(v, bool) else v}`"  # noqa: E731
        _, _, code_col, default_col, why = rows[key]
        assert code_col.startswith(fmt(getattr(ref, n))), (key, code_col)
        assert default_col.startswith(fmt(getattr(paper, n))), (key, default_col)
        assert why
