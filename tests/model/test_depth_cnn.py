"""Depth CNN (``vln_jax.model.depth_cnn``) against a torch reference written here.

The reference is ``nn.Conv2d`` / ``nn.GroupNorm`` / ``nn.ReLU`` / ``nn.AdaptiveAvgPool2d`` /
``nn.Linear`` with the same weights; depth preprocessing is checked against ``torch.where`` +
normalisation + ``F.interpolate(mode="bilinear", align_corners=False)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from vln_jax.model import conv, depth_cnn
from vln_jax.model.vision_config import VisionConfig, vision_preset

CFG = VisionConfig(depth_height=64, depth_width=64)  # paper widths (16/32/64 -> 512), 64x64


class TorchDepthCNN(nn.Module):
    def __init__(self, channels=(16, 32, 64), groups=8, out=512) -> None:
        super().__init__()
        cs = (1,) + tuple(channels)
        self.convs = nn.ModuleList(
            nn.Conv2d(cs[i], cs[i + 1], 3, 2, 1) for i in range(len(channels))
        )
        self.norms = nn.ModuleList(nn.GroupNorm(groups, c) for c in channels)
        self.relu = nn.ReLU()
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(cs[-1], out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, 1, H, W] -> [B, out]
        for c, n in zip(self.convs, self.norms, strict=True):
            x = self.relu(n(c(x)))
        return self.fc(torch.flatten(self.pool(x), 1))


def torch_preprocess(depth: np.ndarray, mean: float, std: float, fill: float, hw) -> torch.Tensor:
    d = torch.from_numpy(depth)  # [B, H, W]
    d = torch.where(torch.isfinite(d), d, torch.tensor(fill, dtype=d.dtype))
    d = (d - mean) / std
    return F.interpolate(d[:, None], size=hw, mode="bilinear", align_corners=False)  # [B,1,h,w]


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


@pytest.mark.parametrize(
    "hw_in,hw_out",
    [((37, 53), (64, 64)), ((100, 80), (24, 30)), ((480, 640), (224, 224)), ((5, 7), (5, 7))],
)
def test_bilinear_resize_matches_torch_interpolate(hw_in, hw_out) -> None:
    rng = np.random.default_rng(hw_in[0])
    x = rng.standard_normal((2,) + hw_in).astype(np.float32)  # [C, H, W]
    ref = F.interpolate(
        torch.from_numpy(x)[None], size=hw_out, mode="bilinear", align_corners=False
    )
    ref = ref[0].numpy().transpose(1, 2, 0)  # [h, w, C]
    y = conv.resize_bilinear(jnp.asarray(x.transpose(1, 2, 0)), hw_out)  # [h, w, C]
    assert y.shape == ref.shape
    # Source coordinates round as torch's (float32, fused multiply-add): differences are a few
    # float32 ulps of the output, not the ~1e-5 a float64 coordinate would give.
    np.testing.assert_allclose(np.asarray(y), ref, rtol=0, atol=2e-6)


def test_group_norm_matches_torch() -> None:
    rng = np.random.default_rng(0)
    x = (3.0 + 2.0 * rng.standard_normal((2, 16, 9, 7))).astype(np.float32)
    m = nn.GroupNorm(8, 16)
    with torch.no_grad():
        m.weight.uniform_(0.5, 1.5)
        m.bias.normal_()
        ref = m(torch.from_numpy(x)).numpy().transpose(0, 2, 3, 1)
    p = {
        "scale": jnp.asarray(m.weight.detach().numpy()),
        "bias": jnp.asarray(m.bias.detach().numpy()),
    }
    y = conv.group_norm(p, jnp.asarray(x.transpose(0, 2, 3, 1)), groups=8)
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-5, atol=1e-5)


def test_depth_cnn_parity_with_preprocessing() -> None:
    torch.manual_seed(0)
    ref_model = TorchDepthCNN().eval()
    with torch.no_grad():
        for n in ref_model.norms:  # non-trivial affine
            n.weight.uniform_(0.5, 1.5)
            n.bias.normal_(0.0, 0.1)
    params = depth_cnn.from_torch_state_dict(
        {k: v.detach().numpy() for k, v in ref_model.state_dict().items()}, CFG
    )
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.2, 8.0, size=(2, 90, 120)).astype(np.float32)  # [B, H, W] metres
    depth[0, :5, :7] = np.inf
    depth[1, 40:50, 60:61] = np.nan
    depth[1, 0, 0] = -np.inf
    mean, std, fill, hw = 2.5, 1.7, 10.0, (CFG.depth_height, CFG.depth_width)

    x_ref = torch_preprocess(depth, mean, std, fill, hw)  # [B, 1, h, w]
    pre = jax.vmap(lambda d: depth_cnn.preprocess_depth(d, mean, std, fill, hw))
    x = np.asarray(pre(jnp.asarray(depth)))  # [B, h, w, 1]
    assert x.shape == (2, 64, 64, 1) and np.isfinite(x).all()
    np.testing.assert_allclose(x, x_ref.numpy().transpose(0, 2, 3, 1), rtol=1e-5, atol=1e-5)

    with torch.no_grad():
        ref = ref_model(x_ref).numpy()  # [B, 512]
    f = jax.jit(jax.vmap(lambda p, v: depth_cnn.apply(p, v, CFG), (None, 0)))
    out = np.asarray(f(params, jnp.asarray(x)))
    assert out.shape == (2, 512)
    err = rel_err(out, ref)
    print(f"depth CNN parity: rel err {err:.2e}")
    assert err < 1e-4, f"depth CNN vs torch reference: rel err {err:.2e}"


def test_vmap_matches_per_example_and_importer_errors() -> None:
    cfg = vision_preset("small")
    params = depth_cnn.init(jax.random.PRNGKey(0), cfg)
    xs = jax.random.normal(jax.random.PRNGKey(1), (3, cfg.depth_height, cfg.depth_width, 1))
    batched = np.asarray(
        jax.jit(jax.vmap(lambda p, x: depth_cnn.apply(p, x, cfg), (None, 0)))(params, xs)
    )
    assert batched.shape == (3, cfg.depth_dim)
    one = jax.jit(lambda p, x: depth_cnn.apply(p, x, cfg))
    for i in range(3):
        np.testing.assert_allclose(batched[i], np.asarray(one(params, xs[i])), rtol=1e-5, atol=1e-6)

    sd = {k: v.detach().numpy() for k, v in TorchDepthCNN().state_dict().items()}
    del sd["norms.1.bias"]
    with pytest.raises(ValueError, match="missing key 'norms.1.bias'"):
        depth_cnn.from_torch_state_dict(sd, CFG)
    sd = {k: v.detach().numpy() for k, v in TorchDepthCNN(out=256).state_dict().items()}
    with pytest.raises(
        ValueError, match=r"'fc.weight' has shape \(256, 64\), expected \(512, 64\)"
    ):
        depth_cnn.from_torch_state_dict(sd, CFG)


def test_bad_input_names_expected_shape() -> None:
    params = depth_cnn.init(jax.random.PRNGKey(0), CFG)
    with pytest.raises(ValueError, match=r"\[64, 64, 1\]"):
        depth_cnn.apply(params, jnp.zeros((64, 64, 3)), CFG)
    with pytest.raises(ValueError, match=r"\[64, 64, 1\]"):
        depth_cnn.apply(params, jnp.zeros((2, 64, 64, 1)), CFG)
    with pytest.raises(ValueError, match=r"float dtype"):
        depth_cnn.apply(params, jnp.zeros((64, 64, 1), jnp.int32), CFG)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        depth_cnn.preprocess_depth(jnp.zeros((2, 64, 64)), 0.0, 1.0, 0.0, (64, 64))
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        depth_cnn.preprocess_depth(jnp.zeros((64, 64), jnp.uint16), 0.0, 1.0, 0.0, (64, 64))
    with pytest.raises(ValueError, match="std"):
        depth_cnn.preprocess_depth(jnp.zeros((64, 64)), 0.0, 0.0, 0.0, (64, 64))
