"""Parameter counts at the reference sizes, derived by hand from reference/ganhead.md §2.6,
plus output shapes, initialisation properties and the positional encoding.

Counting rules: nn.Linear(i, o) = i*o + o; with weight norm add the gain g (o values);
Conv3d(i, o, 3) = 27*i*o + o. Every ImplicitMLP layer is weight-normalised (the reference
configs turn weight norm on); the blend-basis head of C is a plain Linear (zero-initialised,
which weight norm cannot represent); generator convolutions and style layers are plain.
"""

import torch

from headprep.model.components.encodings import PositionalEncoding
from headprep.model.config import ModelConfig
from headprep.model.ganhead import GANHead, count_parameters

# --- 3D style generator (z 256 -> (64, 16, 64, 64)) --------------------------------------
GEN = (
    256 * 2 * 8 * 8  # learned constant (1, 256, 2, 8, 8)                       = 32,768
    + (256 * 512 + 512)  # AdaIN style of the constant: Linear(256 -> 2*256)      = 131,584
    + (27 * 256 * 128 + 128)  # block 1: Conv3d 256 -> 128                       = 884,864
    + (256 * 256 + 256)  # block 1 style: Linear(256 -> 2*128)                   = 65,792
    + (27 * 128 * 64 + 64)  # block 2: Conv3d 128 -> 64                          = 221,248
    + (256 * 128 + 128)  # block 2 style: Linear(256 -> 2*64)                    = 32,896
    + (27 * 64 * 64 + 64)  # block 3: Conv3d 64 -> 64 (LeakyReLU only)           = 110,656
)  # = 1,479,808
# --- occupancy MLP G: 256 x 4, skip at 4, PE multires 4 (27-d), 64-d feature at layer 0 ----
WN = lambda i, o: i * o + o + o  # noqa: E731  weight-normalised Linear: v, bias, gain
G = (
    WN(27 + 64, 256)  # layer 0                                                      = 23,808
    + WN(256, 256) * 2  # layers 1, 2                                                = 132,096
    + WN(256, 256 - 27)  # layer 3 feeds the skip: 229 outputs (the 229-d feature)  = 59,082
    + WN(229 + 27, 1)  # layer 4: [h, PE] / sqrt 2 -> occupancy logit               = 258
)  # = 215,244
# --- skinning / blend-basis net C: 128 x 4 on xyz, 5 logits, head from hidden layer 3 ------
C = (
    WN(3, 128)
    + WN(128, 128) * 3
    + WN(128, 5)  # 640 + 49,920 + 650
    + (128 * 258 + 258)  # blend head: 36*3 pose + 3*50 expression = 258 outputs  = 33,282
)  # = 84,492
# --- shape-removal net D: 128 x 4 on [xyz, betas 100], 3 outputs ---------------------------
D = WN(3 + 100, 128) + WN(128, 128) * 3 + WN(128, 3)  # 13,440 + 49,920 + 390 = 63,750
N_SCANS = 7
Z = N_SCANS * 256  # shape codes (n_s = 256), one row per scan


def test_reference_parameter_counts(rflame):
    model = GANHead(ModelConfig(), rflame, n_scans=N_SCANS)
    assert (GEN, G, C, D) == (1_479_808, 215_244, 84_492, 63_750)
    assert count_parameters(model.occupancy.generator) == GEN
    assert count_parameters(model.occupancy.mlp) == G
    assert count_parameters(model.deformer.skinning) == C
    assert count_parameters(model.deformer.shape_removal) == D
    assert count_parameters(model.z_shape) == Z
    assert count_parameters(model) == GEN + G + C + D + Z  # FLAME6 arrays are buffers, not parameters
    assert model.occupancy.feature_dim == 229


def test_reference_shapes_and_initialisation(rflame):
    torch.manual_seed(0)
    model = GANHead(ModelConfig(), rflame, n_scans=2)
    assert torch.count_nonzero(model.z_shape.weight) == 0  # auto-decoder codes start at zero
    vol = model.volume(torch.tensor([0, 1]))
    assert vol.shape == (2, 64, 16, 64, 64)
    x = torch.rand(2, 100, 3) * 2 - 1
    logits, feat = model.occupancy(x, vol)
    assert logits.shape == (2, 100) and feat.shape == (2, 100, 229)
    w, P, E = model.deformer.skinning(x)
    assert w.shape == (2, 100, 5) and P.shape == (2, 100, 36, 3) and E.shape == (2, 100, 3, 50)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 100), rtol=0, atol=1e-6)
    # zero-initialised heads: uniform weights, zero bases, D = identity
    torch.testing.assert_close(w, torch.full_like(w, 0.2), rtol=0, atol=1e-6)
    assert torch.count_nonzero(P) == 0 and torch.count_nonzero(E) == 0
    betas = torch.randn(2, 1, 100)
    torch.testing.assert_close(model.deformer.shape_removal(x, betas), x, rtol=0, atol=0)
    # geometric init: a ball that is inside near the origin and outside far away
    near = model.occupancy(torch.zeros(2, 1, 3) + 0.05, vol)[0]
    far = model.occupancy(torch.full((2, 1, 3), 3.0), vol)[0]
    assert (near > 0).all() and (far < 0).all()


def test_positional_encoding_layout():
    pe = PositionalEncoding(3, 4)
    assert pe.get_out_dim() == 27
    x = torch.tensor([[0.1, -0.2, 0.3]])
    y = pe(x)
    torch.testing.assert_close(y[:, :3], x, rtol=0, atol=0)
    # frequency 2^2, sin block then cos block
    torch.testing.assert_close(y[:, 3 + 2 * 6 : 3 + 2 * 6 + 3], torch.sin(4 * x), rtol=0, atol=1e-7)
    torch.testing.assert_close(y[:, 3 + 2 * 6 + 3 : 3 + 3 * 6], torch.cos(4 * x), rtol=0, atol=1e-7)


def test_tiny_preset_is_small(rflame):
    ref = count_parameters(GANHead(ModelConfig(), rflame, 1))
    tiny = count_parameters(GANHead(ModelConfig.tiny(), rflame, 1))
    assert tiny < 0.05 * ref
