"""Tests of torchrl_devdagger.modules.encoders (PixelEncoder, make_encoder)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from torchrl_devdagger.modules import PixelEncoder, make_encoder
from torchrl_devdagger.modules.encoders import _ConvOperatorNorm


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.mark.parametrize("architecture", ["plain", "spectral_residual"])
@pytest.mark.parametrize("latent_dim", [2, 4, 8, 16])
def test_output_shapes_default_geometry(architecture, latent_dim):
    enc = PixelEncoder(latent_dim, architecture=architecture).eval()
    with torch.no_grad():
        assert enc(torch.rand(3, 6, 64, 64)).shape == (3, latent_dim)
        assert enc(torch.rand(6, 64, 64)).shape == (latent_dim,)
        assert enc(torch.rand(2, 5, 6, 64, 64)).shape == (2, 5, latent_dim)
        assert enc(torch.rand(0, 6, 64, 64)).shape == (0, latent_dim)
    # the paper's head: 6 channels * 4 * 4 = 96 -> 24 -> latent
    linears = [m for m in enc.head if isinstance(m, nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(96, 24), (24, latent_dim)]
    assert enc.flat_features == 96


def test_plain_is_the_papers_network():
    enc = PixelEncoder()
    convs = [m for m in enc.conv if isinstance(m, nn.Conv2d)]
    assert len(convs) == 4 and all(c.kernel_size == (5, 5) and c.padding == (2, 2) and c.out_channels == 6 for c in convs)
    assert sum(isinstance(m, nn.BatchNorm2d) for m in enc.conv) == 4
    assert sum(isinstance(m, nn.MaxPool2d) for m in enc.conv) == 4
    assert isinstance(enc.head[-1], nn.Linear)  # no activation after the last layer
    assert enc.state_head is None


def test_batch_dims_match_single_calls_in_eval_mode():
    for arch in ("plain", "spectral_residual"):
        enc = PixelEncoder(4, image_size=16, blocks=2, architecture=arch).eval()
        x = torch.rand(2, 3, 6, 16, 16)
        with torch.no_grad():
            batched = enc(x)
            single = torch.stack([torch.stack([enc(x[i, j]) for j in range(3)]) for i in range(2)])
        torch.testing.assert_close(batched, single, atol=1e-5, rtol=1e-5)


def test_uint8_input_is_scaled():
    enc = PixelEncoder(4, image_size=16, blocks=2).eval()
    x = torch.randint(0, 256, (4, 6, 16, 16), dtype=torch.uint8)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), enc(x.float() / 255.0))


def test_state_head_and_hidden_sizes():
    enc = PixelEncoder(8, image_size=32, blocks=3, channels=4, hidden_sizes=(10, 9), state_head_dim=4)
    assert isinstance(enc.state_head, nn.Linear) and enc.state_head.in_features == 8 and enc.state_head.out_features == 4
    linears = [m for m in enc.head if isinstance(m, nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(64, 10), (10, 9), (9, 8)]
    assert enc(torch.rand(2, 6, 32, 32)).shape == (2, 8)
    single = PixelEncoder(3, image_size=16, blocks=2, hidden_sizes=())
    assert len([m for m in single.head if isinstance(m, nn.Linear)]) == 1


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(latent_dim=0), "latent_dim"),
        (dict(latent_dim=2.5), "latent_dim"),
        (dict(architecture="resnet"), "architecture"),
        (dict(blocks=0), "blocks"),
        (dict(blocks=7), "blocks"),
        (dict(channels=0), "channels"),
        (dict(in_channels=0), "in_channels"),
        (dict(spectral_coeff=1.0), "spectral_coeff"),
        (dict(spectral_coeff=-0.5), "spectral_coeff"),
        (dict(state_head_dim=-1), "state_head_dim"),
        (dict(image_size=(64, 64, 3)), "image_size"),
        (dict(hidden_sizes=(24, 0)), "hidden_sizes"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field) as info:
        PixelEncoder(**kwargs)
    value = next(iter(kwargs.values()))
    if not isinstance(value, tuple):
        assert repr(value) in str(info.value) or str(value) in str(info.value)


def test_input_shape_is_checked():
    enc = PixelEncoder(4)
    with pytest.raises(ValueError, match=r"\[\.\.\., C, H, W\] = \[\.\.\., 6, 64, 64\].*\(2, 3, 64, 64\)"):
        enc(torch.rand(2, 3, 64, 64))
    with pytest.raises(ValueError, match="expected images of shape"):
        enc(torch.rand(64, 64))


def test_make_encoder_round_trip_and_errors():
    enc = make_encoder("spectral_residual", latent_dim=8, image_size=16, blocks=2)
    assert enc.architecture == "spectral_residual" and enc.latent_dim == 8
    clone = make_encoder(enc.config())
    assert clone.config() == enc.config()
    assert make_encoder(enc) is enc
    assert make_encoder(enc, latent_dim=2).latent_dim == 2
    with pytest.raises(ValueError, match="name_or_cfg"):
        make_encoder("vit")
    with pytest.raises(ValueError, match="unknown config key"):
        make_encoder({"architecture": "plain", "depth": 3})


# --------------------------------------------------------------------------------------- Lipschitz
def _conv_matrix_norm(weight: torch.Tensor, shape) -> float:
    c, h, w = shape
    eye = torch.eye(c * h * w).view(-1, c, h, w)
    M = F.conv2d(eye, weight, padding=1).flatten(1)
    return float(torch.linalg.matrix_norm(M, 2))


def test_conv_operator_norm_is_the_true_norm():
    w = torch.randn(4, 3, 3, 3)
    norm = _ConvOperatorNorm(w, (3, 6, 6), padding=1, target=1.0)
    exact = _conv_matrix_norm(w, (3, 6, 6))
    assert abs(float(norm.sigma) - exact) < 0.02 * exact
    # the reshaped-matrix spectral norm underestimates it: it would not bound the layer
    assert float(torch.linalg.matrix_norm(w.reshape(4, -1), 2)) < 0.9 * exact
    with torch.no_grad():
        assert _conv_matrix_norm(norm(w), (3, 6, 6)) <= 1.0 + 0.02


def test_spectral_residual_layers_are_lipschitz_bounded():
    enc = PixelEncoder(4, image_size=8, blocks=1, channels=3, architecture="spectral_residual")
    opt = torch.optim.SGD(enc.parameters(), lr=1.0)
    for _ in range(20):  # large steps try to blow the weights up; the parametrization keeps the bound
        opt.zero_grad()
        enc(torch.rand(8, 6, 8, 8)).square().sum().backward()
        opt.step()
    enc.train()
    with torch.no_grad():
        enc(torch.rand(2, 6, 8, 8))  # a train-mode forward refreshes the power iterations
    enc.eval()
    block = enc.conv[2]
    with torch.no_grad():
        assert _conv_matrix_norm(enc.conv[0].weight, (6, 8, 8)) <= 1.0 + 0.03
        assert _conv_matrix_norm(block.conv_a.weight, (3, 4, 4)) <= 1.0 + 0.03
        assert _conv_matrix_norm(block.conv_b.weight, (3, 4, 4)) <= enc.spectral_coeff * 1.03


def test_spectral_residual_distance_ratios_bounded_vs_plain():
    """Feature distance / input distance: bounded above, and distances kept far better than by the plain CNN."""
    x = torch.rand(64, 6, 16, 16)
    y = x + 0.05 * torch.randn_like(x)  # near-duplicates
    z = torch.rand(64, 6, 16, 16)  # unrelated frames
    input_far_near = ((x - z).flatten(1).norm(dim=-1).mean() / (x - y).flatten(1).norm(dim=-1).mean()).item()
    stats = {}
    for arch in ("plain", "spectral_residual"):
        enc = PixelEncoder(16, image_size=16, blocks=2, architecture=arch).eval()
        with torch.no_grad():
            fx, fy, fz = enc(x), enc(y), enc(z)
        ratios = torch.cat([
            (fx - fy).norm(dim=-1) / (x - y).flatten(1).norm(dim=-1),
            (fx - fz).norm(dim=-1) / (x - z).flatten(1).norm(dim=-1),
        ])
        far_near = ((fx - fz).norm(dim=-1).mean() / (fx - fy).norm(dim=-1).mean()).item()
        stats[arch] = (ratios, far_near)
        if arch == "spectral_residual":
            # stem <= 1, each 2x2 average pool 1/2, each block <= 1 + c, spectral-normalized head <= 1
            bound = (0.5 * (1 + enc.spectral_coeff)) ** enc.blocks * 1.02
            assert (ratios <= bound).all(), (ratios.max(), bound)
    (r_plain, fn_plain), (r_spec, fn_spec) = stats["plain"], stats["spectral_residual"]
    assert fn_spec > 3  # novel inputs map farther than near-duplicates
    assert fn_spec > 0.8 * input_far_near  # ... about as much farther as they are in pixel space
    assert fn_spec > 1.3 * fn_plain  # the plain CNN compresses large distances relative to small ones
    assert r_spec.max() / r_spec.min() < r_plain.max() / r_plain.min()  # a tighter two-sided ratio


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_forward():
    for arch in ("plain", "spectral_residual"):
        enc = PixelEncoder(4, architecture=arch).cuda()
        enc.train()
        out = enc(torch.rand(4, 6, 64, 64, device="cuda"))
        out.sum().backward()
        assert out.device.type == "cuda"


# --------------------------------------------------------------------------------- frame differences
def test_frame_differences_feed_the_first_conv_standardized_on_their_own():
    """Two RGB frames and one action plane: the conv reads the 7 standardized channels, then the 3 differences
    ``frame_1 - frame_0`` standardized by their own mean image and std; the plane is not differenced."""
    enc = PixelEncoder(2, in_channels=7, image_size=16, blocks=2, frame_differences=True, frames=2)
    assert enc.conv_in_channels == 10 and enc.conv[0].in_channels == 10
    x = torch.rand(32, 7, 16, 16)
    x[:, 3:6] = x[:, :3] + 0.01 * torch.randn(32, 3, 16, 16)  # a small motion on top of the same scene
    enc.set_input_statistics(x)
    diff = x[:, 3:6] - x[:, :3]
    torch.testing.assert_close(enc.diff_mean, diff.mean(0))
    torch.testing.assert_close(enc.diff_scale, (diff - diff.mean(0)).std())
    assert float(enc.diff_scale) < 0.1 * float(enc.pixel_scale)  # the motion's own scale, not the scene's
    seen = {}
    enc.conv[0].register_forward_hook(lambda module, args, out: seen.update(input=args[0]))  # returns None
    enc.eval()(x)
    expected = torch.cat([(x - enc.pixel_mean) / enc.pixel_scale, (diff - enc.diff_mean) / enc.diff_scale], 1)
    torch.testing.assert_close(seen["input"], expected)


def test_frame_differences_round_trip_and_refuse_a_single_frame():
    enc = PixelEncoder(2, image_size=16, blocks=2, frame_differences=True)
    enc.set_input_statistics(torch.rand(8, 6, 16, 16))
    clone = make_encoder(enc.config())
    clone.load_state_dict(enc.state_dict())
    x = torch.rand(4, 6, 16, 16)
    torch.testing.assert_close(clone.eval()(x), enc.eval()(x))
    assert clone.config()["frame_differences"] and clone.frames == 2
    # an encoder saved before the option existed (no such keys) loads without the differences
    old = {k: v for k, v in PixelEncoder(2, image_size=16, blocks=2).config().items() if not k.startswith("frame")}
    assert make_encoder(old).conv_in_channels == 6 and "diff_mean" not in make_encoder(old).state_dict()
    with pytest.raises(ValueError, match="at least 2 stacked frames"):
        PixelEncoder(2, in_channels=3, image_size=16, blocks=2, frame_differences=True)
    with pytest.raises(ValueError, match=r"PixelEncoder\(frames\)=3"):
        PixelEncoder(2, in_channels=6, image_size=16, blocks=2, frames=3)
