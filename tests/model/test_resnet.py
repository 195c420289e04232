"""ResNet-18 (``vln_jax.model.resnet``) and conv primitives (``vln_jax.model.conv``).

References, all torch on CPU with the same weights:
- transformers ``ResNetModel`` (basic blocks, ResNet-18 sizes), random weights and randomised BN
  running statistics, eval mode -> ``from_hf_resnet_state_dict``;
- a torchvision-layout ResNet-18 written below (torchvision is not installed here), loaded
  strictly from the HF weights through a hand-written renaming map -> ``from_torchvision_state_dict``;
- ``torch.nn`` conv / BN / max pool for the primitives.
Inputs are 64x64 so the suite stays fast.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from torch import nn

from vln_jax.config import ConfigError
from vln_jax.model import conv, resnet
from vln_jax.model.vision_config import IMAGENET_MEAN, IMAGENET_STD, VisionConfig, vision_preset

HW = 64
CFG = VisionConfig(image_height=HW, image_width=HW)  # ResNet-18 widths, small images
RTOL = 1e-4


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / max |b|."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


# ---------------------------------------------------------------------------------------------
# References
# ---------------------------------------------------------------------------------------------


def _randomise_bn(model: nn.Module, gen: torch.Generator) -> None:
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            c = m.num_features
            m.weight.data = torch.rand(c, generator=gen) + 0.5
            m.bias.data = 0.1 * torch.randn(c, generator=gen)
            m.running_mean.data = 0.1 * torch.randn(c, generator=gen)
            m.running_var.data = torch.rand(c, generator=gen) + 0.5


@pytest.fixture(scope="module")
def hf_model() -> nn.Module:
    from transformers import ResNetConfig, ResNetModel

    torch.manual_seed(0)
    m = ResNetModel(
        ResNetConfig(
            layer_type="basic",
            depths=[2, 2, 2, 2],
            hidden_sizes=[64, 128, 256, 512],
            embedding_size=64,
        )
    )
    _randomise_bn(m, torch.Generator().manual_seed(1))
    return m.eval()


def _sd_numpy(model: nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def images() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(2, HW, HW, 3), dtype=np.uint8)  # [B, H, W, 3]


def _torch_preprocess(rgb: np.ndarray) -> torch.Tensor:
    """[B, H, W, 3] uint8 -> [B, 3, H, W] float32, ImageNet-normalised (numpy/torch reference)."""
    x = rgb.astype(np.float32) / 255.0
    x = (x - np.array(IMAGENET_MEAN, np.float32)) / np.array(IMAGENET_STD, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


@pytest.fixture(scope="module")
def hf_pooled(hf_model: nn.Module, images: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        out = hf_model(_torch_preprocess(images)).pooler_output  # [B, 512, 1, 1]
    return out[:, :, 0, 0].numpy()  # [B, 512]


class _TVBasicBlock(nn.Module):
    """torchvision.models.resnet.BasicBlock, attribute names included."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU()
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + idt)


class _TVResNet18(nn.Module):
    """torchvision.models.resnet18 key layout (conv1, bn1, layer1..4, fc)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c = 64
        for i, w in enumerate((64, 128, 256, 512)):
            s = 1 if i == 0 else 2
            setattr(
                self, f"layer{i + 1}", nn.Sequential(_TVBasicBlock(c, w, s), _TVBasicBlock(w, w, 1))
            )
            c = w
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, 1000)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # pooled feature, fc not applied
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
        return torch.flatten(self.avgpool(x), 1)


def _hf_to_tv_key(k: str) -> str:
    """HF ResNetModel key -> torchvision key (the renaming written independently of resnet.py)."""
    k = k.replace("embedder.embedder.convolution.", "conv1.")
    k = k.replace("embedder.embedder.normalization.", "bn1.")
    if k.startswith("encoder.stages."):
        _, _, s, _, b, *rest = k.split(".")
        rest = ".".join(rest)
        rest = (
            rest.replace("layer.0.convolution", "conv1")
            .replace("layer.0.normalization", "bn1")
            .replace("layer.1.convolution", "conv2")
            .replace("layer.1.normalization", "bn2")
            .replace("shortcut.convolution", "downsample.0")
            .replace("shortcut.normalization", "downsample.1")
        )
        k = f"layer{int(s) + 1}.{b}.{rest}"
    return k


@pytest.fixture(scope="module")
def tv_model(hf_model: nn.Module) -> nn.Module:
    m = _TVResNet18()
    sd = {_hf_to_tv_key(k): v for k, v in hf_model.state_dict().items()}
    sd["fc.weight"] = m.fc.weight.detach().clone()
    sd["fc.bias"] = m.fc.bias.detach().clone()
    m.load_state_dict(sd, strict=True)  # every torchvision key is covered by the renaming
    return m.eval()


_apply = jax.jit(jax.vmap(resnet.apply, in_axes=(None, 0)))


# ---------------------------------------------------------------------------------------------
# Parity
# ---------------------------------------------------------------------------------------------


def test_preprocess_matches_reference(images: np.ndarray) -> None:
    x = np.asarray(resnet.preprocess(jnp.asarray(images[0])))  # [H, W, 3]
    ref = _torch_preprocess(images[:1])[0].numpy().transpose(1, 2, 0)
    assert x.dtype == np.float32 and x.shape == (HW, HW, 3)
    np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-6)


def test_hf_resnet18_parity(hf_model: nn.Module, images: np.ndarray, hf_pooled: np.ndarray) -> None:
    params = resnet.from_hf_resnet_state_dict(_sd_numpy(hf_model), CFG)
    xs = jax.vmap(resnet.preprocess)(jnp.asarray(images))  # [B, H, W, 3]
    out = np.asarray(_apply(params, xs))  # [B, 512]
    assert out.shape == (2, 512)
    err = rel_err(out, hf_pooled)
    print(f"HF ResNet-18 parity: rel err {err:.2e}")
    assert err < RTOL, f"pooled feature vs transformers ResNetModel: rel err {err:.2e} >= {RTOL}"


def test_torchvision_resnet18_parity(
    tv_model: nn.Module, hf_model: nn.Module, images: np.ndarray, hf_pooled: np.ndarray
) -> None:
    with torch.no_grad():
        tv_out = tv_model(_torch_preprocess(images)).numpy()  # [B, 512]
    # The reference itself agrees with transformers (so the renaming map is right).
    assert rel_err(tv_out, hf_pooled) < 1e-5
    params = resnet.from_torchvision_state_dict(_sd_numpy(tv_model), CFG)  # fc.* ignored
    out = np.asarray(_apply(params, jax.vmap(resnet.preprocess)(jnp.asarray(images))))
    err = rel_err(out, tv_out)
    print(f"torchvision-layout ResNet-18 parity: rel err {err:.2e}")
    assert err < RTOL, f"pooled feature vs torchvision-layout reference: rel err {err:.2e}"
    # Both importers give the same params.
    p_hf = resnet.from_hf_resnet_state_dict(_sd_numpy(hf_model), CFG)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p_hf), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_safetensors_roundtrip(hf_model: nn.Module, tv_model: nn.Module, tmp_path) -> None:
    from safetensors.numpy import save_file

    sd_hf = {k: np.ascontiguousarray(v) for k, v in _sd_numpy(hf_model).items()}
    ref = resnet.from_hf_resnet_state_dict(sd_hf, CFG)
    # transformers ResNetForImageClassification layout: "resnet." prefix + classifier.
    wrapped = {f"resnet.{k}": v for k, v in sd_hf.items()}
    wrapped["classifier.1.weight"] = np.zeros((10, 512), np.float32)
    save_file(wrapped, str(tmp_path / "hf.safetensors"))
    p = resnet.load_safetensors(str(tmp_path / "hf.safetensors"), CFG)
    save_file(
        {k: np.ascontiguousarray(v) for k, v in _sd_numpy(tv_model).items()},
        str(tmp_path / "tv.safetensors"),
    )
    p_tv = resnet.load_safetensors(str(tmp_path / "tv.safetensors"), CFG)
    for a, b, c in zip(
        jax.tree.leaves(p), jax.tree.leaves(ref), jax.tree.leaves(p_tv), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(c), np.asarray(b))
    (tmp_path / "bad.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{trunc")
    with pytest.raises(ValueError, match="bad.safetensors"):
        resnet.load_safetensors(str(tmp_path / "bad.safetensors"))


def test_importer_errors_name_the_key(hf_model: nn.Module) -> None:
    sd = _sd_numpy(hf_model)
    missing = dict(sd)
    del missing["encoder.stages.2.layers.0.shortcut.normalization.running_var"]
    with pytest.raises(ValueError, match=r"missing key 'encoder\.stages\.2\.layers\.0\.shortcut"):
        resnet.from_hf_resnet_state_dict(missing, CFG)
    bad = dict(sd)
    bad["encoder.stages.1.layers.1.layer.0.convolution.weight"] = np.zeros((128, 128, 1, 1))
    with pytest.raises(
        ValueError, match=r"layers\.1\.layer\.0\.convolution\.weight.*\(128, 128, 1, 1\)"
    ):
        resnet.from_hf_resnet_state_dict(bad, CFG)
    extra = dict(sd)
    extra["encoder.stages.0.layers.2.layer.0.convolution.weight"] = np.zeros((64, 64, 3, 3))
    with pytest.raises(ValueError, match="unexpected keys"):
        resnet.from_hf_resnet_state_dict(extra, CFG)
    with pytest.raises(ValueError, match="missing key 'conv1.weight'"):
        resnet.from_torchvision_state_dict(sd, CFG)  # HF keys in the torchvision importer


# ---------------------------------------------------------------------------------------------
# jit / vmap, init, bad input
# ---------------------------------------------------------------------------------------------


def test_vmap_matches_per_example_and_init_shapes() -> None:
    cfg = vision_preset("small")
    params = resnet.init(jax.random.PRNGKey(0), cfg)
    assert len(params["stages"][1][0]) == 6 and "down_conv" not in params["stages"][0][0]
    xs = jax.random.normal(jax.random.PRNGKey(1), (3, cfg.image_height, cfg.image_width, 3))
    f = jax.jit(lambda p, x: resnet.apply(p, x, cfg))
    batched = np.asarray(
        jax.jit(jax.vmap(lambda p, x: resnet.apply(p, x, cfg), (None, 0)))(params, xs)
    )
    assert batched.shape == (3, cfg.rgb_dim)
    for i in range(3):
        np.testing.assert_allclose(batched[i], np.asarray(f(params, xs[i])), rtol=1e-5, atol=1e-6)
    # Training-mode BN pooled over the vmapped batch equals torch's BatchNorm2d in train mode.
    bn = conv.batch_norm_init(3)
    y = jax.vmap(lambda x: conv.batch_norm_train(bn, x, axis_name="b")[0], axis_name="b")(xs)
    ref = nn.BatchNorm2d(3).train()(torch.from_numpy(np.array(xs).transpose(0, 3, 1, 2)))
    np.testing.assert_allclose(np.asarray(y), ref.detach().numpy().transpose(0, 2, 3, 1), atol=1e-5)


def test_bad_input_names_expected_shape() -> None:
    cfg = vision_preset("small")
    params = resnet.init(jax.random.PRNGKey(0), cfg)
    with pytest.raises(ValueError, match=r"\[64, 64, 3\]"):
        resnet.apply(params, jnp.zeros((32, 32, 3)), cfg)
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        resnet.apply(params, jnp.zeros((2, 64, 64, 3)))  # a batch without vmap
    with pytest.raises(ValueError, match=r"float dtype"):
        resnet.apply(params, jnp.zeros((64, 64, 3), jnp.uint8), cfg)
    with pytest.raises(ValueError, match=r"\[H, W, 3\] and dtype uint8"):
        resnet.preprocess(jnp.zeros((64, 64, 3), jnp.float32))
    with pytest.raises(ValueError, match=r"\[H, W, 3\] and dtype uint8"):
        resnet.preprocess(jnp.zeros((64, 64), jnp.uint8))


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="vision.resnet_widths"):
        VisionConfig(resnet_widths=(64, 128, 256))
    with pytest.raises(ConfigError, match="vision.rgb_std"):
        VisionConfig(rgb_std=(0.2, 0.0, 0.2))
    with pytest.raises(ConfigError, match="vision.image_height"):
        VisionConfig(image_height=0)
    with pytest.raises(ConfigError, match="vision.depth_groups"):
        VisionConfig(depth_channels=(12, 32, 64))
    with pytest.raises(ConfigError, match="vision preset"):
        vision_preset("huge")
    assert vision_preset("paper").rgb_dim == 512 and vision_preset("paper").depth_dim == 512
    assert vision_preset("paper").image_height == 224


# ---------------------------------------------------------------------------------------------
# Primitives against torch.nn (odd sizes, to catch padding / floor conventions)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k,stride,pad", [(7, 2, 3), (3, 2, 1), (1, 2, 0), (3, 1, 1)])
def test_conv2d_matches_torch(k: int, stride: int, pad: int) -> None:
    rng = np.random.default_rng(k + stride)
    x = rng.standard_normal((2, 5, 13, 11)).astype(np.float32)  # [N, C, H, W]
    m = nn.Conv2d(5, 4, k, stride, pad, bias=True)
    with torch.no_grad():
        ref = m(torch.from_numpy(x)).numpy().transpose(0, 2, 3, 1)  # [N, H', W', C]
    p = {
        "kernel": jnp.asarray(m.weight.detach().numpy().transpose(2, 3, 1, 0)),
        "bias": jnp.asarray(m.bias.detach().numpy()),
    }
    y = conv.conv2d(p, jnp.asarray(x.transpose(0, 2, 3, 1)), stride=stride, padding=pad)
    assert y.shape == ref.shape
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-5, atol=1e-5)


def test_max_pool_and_batch_norm_match_torch() -> None:
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((2, 3, 13, 10)) - 3.0).astype(np.float32)  # negative: -inf padding
    ref = nn.MaxPool2d(3, 2, 1)(torch.from_numpy(x)).numpy().transpose(0, 2, 3, 1)
    y = conv.max_pool(jnp.asarray(x.transpose(0, 2, 3, 1)))
    np.testing.assert_array_equal(np.asarray(y), ref)
    bn_t = nn.BatchNorm2d(3).eval()
    _randomise_bn(bn_t, torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = bn_t(torch.from_numpy(x)).numpy().transpose(0, 2, 3, 1)
    p = {
        "scale": bn_t.weight,
        "bias": bn_t.bias,
        "mean": bn_t.running_mean,
        "var": bn_t.running_var,
    }
    p = {k: jnp.asarray(v.detach().numpy()) for k, v in p.items()}
    np.testing.assert_allclose(
        np.asarray(conv.batch_norm(p, jnp.asarray(x.transpose(0, 2, 3, 1)))),
        ref,
        rtol=1e-5,
        atol=1e-5,
    )
    # Running statistics are buffers: no gradient reaches them (gamma / beta do train).
    g = jax.grad(lambda q: conv.batch_norm(q, jnp.asarray(x.transpose(0, 2, 3, 1))).sum())(p)
    assert not np.any(np.asarray(g["mean"])) and not np.any(np.asarray(g["var"]))
    assert np.all(np.asarray(g["scale"]) != 0)
    # Running-stat update equals torch's (momentum 0.1, unbiased variance).
    bn_t.train()
    with torch.no_grad():
        bn_t(torch.from_numpy(x))
    _, mean, var = conv.batch_norm_train(p, jnp.asarray(x.transpose(0, 2, 3, 1)))
    new = conv.batch_norm_update(p, mean, var, count=2 * 13 * 10)
    np.testing.assert_allclose(
        np.asarray(new["mean"]), bn_t.running_mean.numpy(), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(new["var"]), bn_t.running_var.numpy(), rtol=1e-5, atol=1e-6
    )


def test_max_pool_gradient_matches_torch_with_ties() -> None:
    """The mask-based backward credits each window's first maximum, as torch's saved indices do,
    also when a window holds equal values (ReLU zeros, repeated pixels)."""
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2, 4, 11, 9)).astype(np.float32)
    x[0, :, 2:6, 3:7] = 0.5  # a plateau: ties inside windows
    x[1] = np.maximum(x[1], 0.0)  # ReLU zeros
    g = rng.standard_normal((2, 4, 6, 5)).astype(np.float32)
    xt = torch.from_numpy(x).requires_grad_(True)
    (nn.MaxPool2d(3, 2, 1)(xt) * torch.from_numpy(g)).sum().backward()
    ref = xt.grad.numpy().transpose(0, 2, 3, 1)
    gj = jnp.asarray(g.transpose(0, 2, 3, 1))
    f = jax.jit(jax.grad(lambda v: jnp.sum(conv.max_pool(v) * gj)))
    dx = np.asarray(f(jnp.asarray(x.transpose(0, 2, 3, 1))))
    np.testing.assert_allclose(dx, ref, rtol=1e-6, atol=1e-6)
    # other window / stride / padding, under vmap (the ResNet pools one image at a time)
    for window, stride, padding in ((2, 2, 0), (3, 1, 1), (3, 3, 0)):
        xt = torch.from_numpy(x).requires_grad_(True)
        out = nn.MaxPool2d(window, stride, padding)(xt)
        gg = rng.standard_normal(out.shape).astype(np.float32)
        (out * torch.from_numpy(gg)).sum().backward()
        ggj = jnp.asarray(gg.transpose(0, 2, 3, 1))

        def loss(v, w=window, s=stride, p=padding, gw=ggj):  # noqa: ANN001, ANN202
            return jnp.sum(jax.vmap(lambda im: conv.max_pool(im, window=w, stride=s, padding=p))(v) * gw)

        dx = np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(x.transpose(0, 2, 3, 1))))  # eager: ~4 s of op compiles
        np.testing.assert_allclose(dx, xt.grad.numpy().transpose(0, 2, 3, 1), rtol=1e-6, atol=1e-6,
                                   err_msg=f"window {window} stride {stride} padding {padding}")


def test_conv_batch_norm_folded_equals_conv_then_batch_norm() -> None:
    """The folded conv + inference BN is the same function as conv2d then batch_norm, with the
    same gradients for the kernel, gamma and beta and none for the running statistics."""
    rng = np.random.default_rng(6)
    x = jnp.asarray(rng.standard_normal((2, 9, 8, 5)), jnp.float32)  # [N, H, W, Ci]
    cp = {"kernel": jnp.asarray(rng.standard_normal((3, 3, 5, 7)) * 0.3, jnp.float32),
          "bias": jnp.asarray(rng.standard_normal(7), jnp.float32)}
    bp = {"scale": jnp.asarray(rng.uniform(0.5, 1.5, 7), jnp.float32),
          "bias": jnp.asarray(rng.standard_normal(7), jnp.float32),
          "mean": jnp.asarray(rng.standard_normal(7), jnp.float32),
          "var": jnp.asarray(rng.uniform(0.2, 2.0, 7), jnp.float32)}

    def unfolded(c, b):  # noqa: ANN001, ANN202
        return conv.batch_norm(b, conv.conv2d(c, x, stride=2, padding=1), eps=1e-5)

    def folded(c, b):  # noqa: ANN001, ANN202
        return conv.conv2d_batch_norm(c, b, x, stride=2, padding=1, eps=1e-5)

    with jax.default_matmul_precision("highest"):
        np.testing.assert_allclose(np.asarray(folded(cp, bp)), np.asarray(unfolded(cp, bp)),
                                   rtol=1e-5, atol=1e-5)
        w = jnp.asarray(rng.standard_normal((2, 5, 4, 7)), jnp.float32)
        ga = jax.grad(lambda c, b: jnp.sum(folded(c, b) * w), argnums=(0, 1))(cp, bp)
        gb = jax.grad(lambda c, b: jnp.sum(unfolded(c, b) * w), argnums=(0, 1))(cp, bp)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    assert not np.any(np.asarray(ga[1]["mean"])) and not np.any(np.asarray(ga[1]["var"]))
