"""Table-2 protocol switches of ``headprep evaluate``: the FLAME row of a known synthetic
case against a hand computation under every frame x Chamfer variant x face rule, and the
colour unit on a model row.

The case (FLAME frame, metres; training frame = 6 x FLAME + 0.1 along z): the "fitted
FLAME mesh" is two triangles of side 1e-9 m, A at a = (0, 0, 0.05) (the FLAME ``face``
region) and B at b = (0, 0, -0.05), so every FLAME sample lies on a or b whatever the
draw. The scan's surface points are

    g1 = a + (0.004, 0, 0)    g2 = a + (0, 0.010, 0)    g5 = a + (0, 0, -0.035)
    g3 = b + (0.004, 0, 0)    g4 = b + (0, 0, -0.020)

Hand distances (metres): a FLAME point at a or at b is 0.004 from g1 or g3 (its nearest);
g1..g5 lie 0.004, 0.010, 0.004, 0.020, 0.035 from the nearest of a, b. Face regions:
``flame_face`` (nearest FLAME vertex in A) takes g1, g2, g5 and a; ``z_half`` (training
z > z_max / 2 = 0.2) takes g1, g2 (z 0.4) and a, not g5 (z 0.19).
"""

from types import SimpleNamespace

import numpy as np
import pytest

from headprep.infer import metrics as M
from headprep.infer.evaluate import METHOD_FLAME, METHOD_MODEL, EvalSettings, evaluate_scan

A, B = np.array([0.0, 0.0, 0.05]), np.array([0.0, 0.0, -0.05])
G = np.array(
    [A + [0.004, 0, 0], A + [0, 0.010, 0], B + [0.004, 0, 0], B + [0, 0, -0.020], A + [0, 0, -0.035]]
)
ACC = [0.004]  # every FLAME sample's distance to the scan (both clusters alike)
COMP = {
    "full": [0.004, 0.010, 0.004, 0.020, 0.035],
    "flame_face": [0.004, 0.010, 0.035],
    "z_half": [0.004, 0.010],
}
T_F2T = np.diag([6.0, 6.0, 6.0, 1.0])
T_F2T[2, 3] = 0.1
K = {"flame6": 6.0, "flame_m": 1.0, "mm": 1000.0}  # frame lengths per FLAME metre
EPS = 1e-9  # triangle size: the samples' spread around a and b (metres)


def case():
    tri = np.array([[0, 0, 0], [EPS, 0, 0], [0, EPS, 0]])
    fit = SimpleNamespace(vertices=np.concatenate([A + tri, B + tri]), faces=np.array([[0, 1, 2], [3, 4, 5]]))
    train = (T_F2T[:3, :3] @ G.T).T + T_F2T[:3, 3]
    sample = SimpleNamespace(surf_points=train, surf_colors=np.full((len(G), 3), 0.5), T_flame_to_train=T_F2T)
    flame = SimpleNamespace(
        name="two-triangles",
        region_vertices=lambda *names: np.array([0, 1, 2]) if "face" in names else np.zeros(0, np.int64),
    )
    return fit, sample, flame


def hand(chamfer: str, frame: str, region: str, threshold: float = 0.05) -> tuple[float, float]:
    """(Chamfer, F-score %) of the FLAME row from the hand distances above."""
    acc = np.array(ACC) * K[frame]
    comp = np.array(COMP[region]) * K[frame]
    p = 2 if chamfer.startswith("l2sq") else 1
    a, c = np.mean(acc**p), np.mean(comp**p)
    cd = a + c if chamfer.endswith("_sum") else (a + c) / 2
    prec, rec = 100 * np.mean(acc < threshold), 100 * np.mean(comp < threshold)
    return cd, 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)


@pytest.mark.parametrize("face_rule", ["flame_face", "z_half"])
@pytest.mark.parametrize("chamfer", M.CHAMFER_VARIANTS)
@pytest.mark.parametrize("frame", list(M.FRAMES))
def test_flame_row_matches_hand_computation(frame, chamfer, face_rule):
    fit, sample, flame = case()
    st = EvalSettings(n_points=2000, frame=frame, chamfer=chamfer, face_rule=face_rule)
    row = evaluate_scan(fit, sample, flame, st, "s0")[METHOD_FLAME]
    # samples sit within EPS of a / b: lengths exact to ~EPS (x the frame's scale, squared: 2 d EPS)
    tol = 4 * EPS * K[frame] * (1 if chamfer.startswith("l1") else 2 * 0.035 * K[frame])
    for region, comp in (("full", "full"), ("face", face_rule)):
        cd, f = hand(chamfer, frame, comp)
        np.testing.assert_allclose(row[region].chamfer, cd, rtol=0, atol=tol, err_msg=f"{region} chamfer")
        np.testing.assert_allclose(row[region].fscore, f, rtol=0, atol=1e-9, err_msg=f"{region} F-score")
        assert np.isnan(row[region].color)  # FLAME has no colour, in every unit
    assert row["face"].n_gt == len(COMP[face_rule])


def test_hand_values_the_switches_move():
    """The table the test checks against, spelled out once (FLAME6, l1, flame_face): Chamfer
    ((0.004 + 0.0146) / 2) x 6 = 0.0558 full, ((0.004 + 0.016333) / 2) x 6 = 0.061 face; F:
    precision 100, recall 2/5 -> 57.14 full, 1/3 -> 50 face; in metres everything is within
    0.05 (F = 100); in mm nothing is within 0.05 mm (F = 0)."""
    np.testing.assert_allclose(hand("l1", "flame6", "full"), (0.0558, 400 / 7), rtol=0, atol=1e-12)
    np.testing.assert_allclose(hand("l1", "flame6", "flame_face"), (0.061, 50.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(hand("l1", "flame6", "z_half"), (0.033, 200 / 3), rtol=0, atol=1e-12)
    assert hand("l1", "flame_m", "full")[1] == 100.0 and hand("l1", "mm", "full")[1] == 0.0
    np.testing.assert_allclose(hand("l1_sum", "flame6", "full")[0], 2 * 0.0558, rtol=0, atol=1e-12)


@pytest.mark.parametrize("unit, scale", list(M.COLOR_UNITS.items()))
def test_color_unit_on_a_model_row(unit, scale):
    """A reconstruction on the scan's own points whose colours are off by 0.1 in red: colour
    distance 0.1 x the unit's scale (8bit 25.5, percent 10, unit 0.1, signed 0.2), geometry exact."""
    fit, sample, flame = case()
    recon = (sample.surf_points.copy(), sample.surf_colors + [0.1, 0.0, 0.0])
    row = evaluate_scan(fit, sample, flame, EvalSettings(n_points=2000, color_unit=unit), "s0", recon)[
        METHOD_MODEL
    ]
    for region in ("full", "face"):
        np.testing.assert_allclose(row[region].color, 0.1 * scale, rtol=0, atol=1e-12)
        assert row[region].chamfer == 0.0 and row[region].fscore == 100.0


def test_bad_switch_is_a_usage_error():
    from headprep.errors import HeadprepError

    for kw in ({"frame": "metres"}, {"chamfer": "l2"}, {"color_unit": "255"}, {"face_rule": "half"}):
        with pytest.raises(HeadprepError) as exc:
            EvalSettings(**kw)
        assert exc.value.code == "E902"
