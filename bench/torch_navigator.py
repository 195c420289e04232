"""Recurrent-VLN-BERT-Isaac in PyTorch, the same architecture and shapes as
``vln_jax.model.navigator`` (a benchmark baseline, not part of the package).

- Language: BERT embeddings (word, position, token type, LayerNorm) + N post-LN BERT layers
  (exact GELU), once per episode; the state starts as the [CLS] token.
- Vision per frame: ResNet-18 (basic blocks, BatchNorm in inference mode with frozen running
  statistics but trained affine, as the JAX model) -> global average pool; depth CNN (3x3
  stride-2 convs + GroupNorm + ReLU, average pool, linear); concat -> linear -> LayerNorm ->
  dropout -> one visual token per step. All B*T frames go through the CNNs at once.
- Fusion: LXRT layers on [state; visual] (cross-attention to the language tokens, self-attention,
  FFN, post-LN each), the new state carried to the next step by a Python loop over T;
  pooler (dense + tanh) -> action head. The language keys / values of every cross-attention
  are projected once per episode, as the JAX navigator does (``lxrt.language_kv``).
- Dropout only on the visual token (the JAX navigator runs BERT deterministically).

Attention uses ``F.scaled_dot_product_attention`` (PyTorch's fused kernels). The training step
is masked cross-entropy + AdamW (decay on matrices and embedding tables only) + global-norm
clipping + cosine annealing, as ``vln_jax.train.loop.train_step``. ``torch.compile`` is applied
per module (language encoder, vision encoders, recurrent step): compiling the whole forward
would unroll the T-step loop into one huge graph.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn


class MHA(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.h = heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def project_kv(self, xkv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """xkv [B, Lk, D] -> (k, v), each [B, nh, Lk, dh]."""
        b, lk, d = xkv.shape
        dh = d // self.h
        k = self.k(xkv).view(b, lk, self.h, dh).transpose(1, 2)
        v = self.v(xkv).view(b, lk, self.h, dh).transpose(1, 2)
        return k, v

    def forward(self, xq: torch.Tensor, xkv: torch.Tensor | None, mask: torch.Tensor | None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        b, lq, d = xq.shape  # xq [B, Lq, D], xkv [B, Lk, D] (or kv projected), mask [B, Lk] bool
        dh = d // self.h
        q = self.q(xq).view(b, lq, self.h, dh).transpose(1, 2)  # [B, nh, Lq, dh]
        k, v = self.project_kv(xkv) if kv is None else kv  # [B, nh, Lk, dh] each
        am = None if mask is None else mask[:, None, None, :]  # [B, 1, 1, Lk]
        ctx = F.scaled_dot_product_attention(q, k, v, attn_mask=am)  # [B, nh, Lq, dh]
        return self.o(ctx.transpose(1, 2).reshape(b, lq, d))


class BertLayer(nn.Module):
    def __init__(self, d: int, heads: int, inter: int, eps: float):
        super().__init__()
        self.attn = MHA(d, heads)
        self.ln1 = nn.LayerNorm(d, eps=eps)
        self.fc1, self.fc2 = nn.Linear(d, inter), nn.Linear(inter, d)
        self.ln2 = nn.LayerNorm(d, eps=eps)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.ln1(x + self.attn(x, x, mask))
        return self.ln2(x + self.fc2(F.gelu(self.fc1(x))))


class Bert(nn.Module):
    def __init__(self, lc: Any):
        super().__init__()
        d = lc.hidden_size
        self.word = nn.Embedding(lc.vocab_size, d)
        self.pos = nn.Embedding(lc.max_positions, d)
        self.typ = nn.Embedding(lc.type_vocab_size, d)
        self.ln = nn.LayerNorm(d, eps=lc.layer_norm_eps)
        self.layers = nn.ModuleList(
            BertLayer(d, lc.num_heads, lc.intermediate_size, lc.layer_norm_eps)
            for _ in range(lc.num_layers)
        )

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        L = ids.shape[1]  # ids [B, L] int64, mask [B, L] bool
        pos = torch.arange(L, device=ids.device)
        x = self.ln(self.word(ids) + self.pos(pos)[None] + self.typ(torch.zeros_like(ids)))
        for layer in self.layers:
            x = layer(x, mask)
        return x  # [B, L, H]


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, eps: float):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out, eps=eps)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out, eps=eps)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                      nn.BatchNorm2d(c_out, eps=eps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class ResNet(nn.Module):
    def __init__(self, vc: Any):
        super().__init__()
        c0 = vc.resnet_stem_width
        self.stem = nn.Sequential(nn.Conv2d(3, c0, 7, 2, 3, bias=False),
                                  nn.BatchNorm2d(c0, eps=vc.bn_eps), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        blocks, c_in = [], c0
        for s, (depth, c_out) in enumerate(zip(vc.resnet_depths, vc.resnet_widths)):
            for b in range(depth):
                blocks.append(BasicBlock(c_in, c_out, 2 if (b == 0 and s > 0) else 1, vc.bn_eps))
                c_in = c_out
        self.blocks = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3, h, w] -> [N, C]
        return self.blocks(self.stem(x)).mean(dim=(2, 3))


class DepthCNN(nn.Module):
    def __init__(self, vc: Any):
        super().__init__()
        cs = (1,) + tuple(vc.depth_channels)
        self.convs = nn.ModuleList(nn.Conv2d(cs[i], cs[i + 1], 3, 2, 1) for i in range(len(cs) - 1))
        self.norms = nn.ModuleList(nn.GroupNorm(vc.depth_groups, c, eps=vc.gn_eps) for c in cs[1:])
        self.fc = nn.Linear(cs[-1], vc.depth_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, 1, h, w] -> [N, out]
        for conv, norm in zip(self.convs, self.norms):
            x = F.relu(norm(conv(x)))
        return self.fc(x.mean(dim=(2, 3)))


class Vision(nn.Module):
    def __init__(self, vc: Any, hidden: int, eps: float, dropout: float):
        super().__init__()
        self.resnet, self.depth = ResNet(vc), DepthCNN(vc)
        self.proj = nn.Linear(vc.rgb_dim + vc.depth_dim, hidden)
        self.ln = nn.LayerNorm(hidden, eps=eps)
        self.drop = nn.Dropout(dropout)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        f = torch.cat([self.resnet(rgb), self.depth(depth)], dim=-1)  # [N, 1024]
        return self.drop(self.ln(self.proj(f)))  # [N, H]


class LxrtLayer(nn.Module):
    def __init__(self, d: int, heads: int, inter: int, eps: float):
        super().__init__()
        self.cross, self.self_attn = MHA(d, heads), MHA(d, heads)
        self.ln_c, self.ln_s, self.ln_f = (nn.LayerNorm(d, eps=eps) for _ in range(3))
        self.fc1, self.fc2 = nn.Linear(d, inter), nn.Linear(inter, d)

    def forward(self, x: torch.Tensor, lang_kv: tuple[torch.Tensor, torch.Tensor],
                mask: torch.Tensor) -> torch.Tensor:
        x = self.ln_c(x + self.cross(x, None, mask, kv=lang_kv))
        x = self.ln_s(x + self.self_attn(x, x, None))
        return self.ln_f(x + self.fc2(F.gelu(self.fc1(x))))


def _dense(x: torch.Tensor) -> torch.Tensor:
    """``x`` copied to row-major strides, size-1 dims included (``.contiguous()`` keeps a [1, H]
    view of stride L*H). Every recurrent state Step sees must have one layout, or
    torch.compile's stride guard fails and compiles Step (and its backward) again."""
    return x.clone(memory_format=torch.contiguous_format)


class Step(nn.Module):
    """One recurrent step: state [B, H], visual [B, H] -> (new state [B, H], logits [B, A])."""

    def __init__(self, cfg: Any):
        super().__init__()
        lc = cfg.language
        d = lc.hidden_size
        self.layers = nn.ModuleList(
            LxrtLayer(d, lc.num_heads, lc.intermediate_size, lc.layer_norm_eps)
            for _ in range(cfg.lxrt_layers)
        )
        self.pooler = nn.Linear(d, d)
        self.head = nn.Linear(d, cfg.num_actions)

    def language_kv(self, lang: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """lang [B, L, H] -> per layer the cross-attention (k, v) [B, nh, L, dh], once per episode."""
        return [layer.cross.project_kv(lang) for layer in self.layers]

    def forward(self, state, visual, lang_kv, mask):
        x = torch.stack([state, visual], dim=1)  # [B, 2, H]
        for layer, kv in zip(self.layers, lang_kv, strict=True):
            x = layer(x, kv, mask)
        s = _dense(x[:, 0])
        return s, self.head(torch.tanh(self.pooler(s)))


class Navigator(nn.Module):
    def __init__(self, cfg: Any):
        super().__init__()
        lc = cfg.language
        self.bert = Bert(lc)
        self.vision = Vision(cfg.vision, lc.hidden_size, lc.layer_norm_eps, cfg.visual_dropout)
        self.step = Step(cfg)

    def train(self, mode: bool = True) -> Navigator:
        super().train(mode)
        for m in self.modules():  # BN uses running statistics, as the JAX ResNet
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        return self

    def forward(self, ids, mask, rgb, depth):
        """ids/mask [B, L]; rgb [B, T, 3, h, w]; depth [B, T, 1, h, w] -> logits [B, T, A]."""
        b, t = rgb.shape[:2]
        lang = self.bert(ids, mask)  # [B, L, H]
        vis = self.vision(rgb.flatten(0, 1), depth.flatten(0, 1)).view(b, t, -1)  # [B, T, H]
        lang_kv = self.step.language_kv(lang)
        state, out = _dense(lang[:, 0]), []
        for i in range(t):
            state, logits = self.step(state, vis[:, i], lang_kv, mask)
            out.append(logits)
        return torch.stack(out, dim=1)


def masked_ce(logits: torch.Tensor, actions: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    ce = F.cross_entropy(logits.float().flatten(0, 1), actions.flatten(), reduction="none")
    v = valid.flatten().float()
    return (ce * v).sum() / v.sum().clamp_min(1.0)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Decay on matrices / conv kernels / embedding tables (ndim >= 2), not on biases / norms."""
    decay = [p for p in model.parameters() if p.ndim >= 2]
    rest = [p for p in model.parameters() if p.ndim < 2]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def make_train_step(cfg: Any, ocfg: Any, device: str, *, compile_modules: bool,
                    bf16: bool, channels_last: bool = True, seed: int = 0):
    """(model, step(batch) -> loss tensor). ``batch``: dict of torch tensors on ``device``."""
    torch.manual_seed(seed)
    model = Navigator(cfg).to(device)
    if channels_last:
        model.vision.to(memory_format=torch.channels_last)
    model.train()
    opt = torch.optim.AdamW(param_groups(model, ocfg.weight_decay), lr=ocfg.lr,
                            betas=ocfg.betas, eps=ocfg.eps)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=ocfg.period, eta_min=ocfg.min_lr)
    if compile_modules:
        model.bert = torch.compile(model.bert)
        model.vision = torch.compile(model.vision)
        model.step = torch.compile(model.step)
    dev_type = torch.device(device).type

    def step(b: dict[str, torch.Tensor]) -> torch.Tensor:
        opt.zero_grad(set_to_none=True)
        with torch.autocast(dev_type, dtype=torch.bfloat16, enabled=bf16):
            logits = model(b["ids"], b["lang_mask"], b["rgb"], b["depth"])
            loss = masked_ce(logits, b["actions"], b["valid"])
        loss.backward()
        if ocfg.clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), ocfg.clip_norm)
        opt.step()
        sched.step()
        return loss.detach()

    return model, step


def synthetic_batch(cfg: Any, batch: int, steps: int, device: str, *, channels_last: bool = True,
                    seed: int = 0) -> dict[str, torch.Tensor]:
    """Random episodes of the navigator's input shapes (NCHW frames, as torch convs want)."""
    g = torch.Generator(device=device).manual_seed(seed)
    lc, vc = cfg.language, cfg.vision
    L = lc.max_len
    kw = {"generator": g, "device": device}
    n_tok = torch.randint(5, L + 1, (batch,), **kw)
    mask = torch.arange(L, device=device)[None] < n_tok[:, None]
    ids = torch.randint(5, lc.vocab_size, (batch, L), **kw) * mask
    rgb = torch.randn(batch * steps, 3, vc.image_height, vc.image_width, **kw)
    depth = torch.randn(batch * steps, 1, vc.depth_height, vc.depth_width, **kw)
    out = {
        "ids": ids, "lang_mask": mask, "rgb": rgb, "depth": depth,
        "actions": torch.randint(0, cfg.num_actions, (batch, steps), **kw),
        "valid": torch.ones(batch, steps, dtype=torch.bool, device=device),
    }
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    for k in ("rgb", "depth"):  # [B*T, C, h, w] in memory, seen as [B, T, C, h, w]
        out[k] = out[k].contiguous(memory_format=fmt).unflatten(0, (batch, steps))
    return out


def n_values(model: nn.Module) -> int:
    """Parameters + float buffers (BN running statistics), the JAX pytree's leaf count."""
    bufs = [b for b in model.buffers() if b.is_floating_point()]
    return sum(p.numel() for p in model.parameters()) + sum(b.numel() for b in bufs)


def value_counts(cfg: Any) -> dict[str, int]:
    """Sizes by part (compare with ``vln_jax.model.nn.count_params`` of the JAX params)."""
    m = Navigator(cfg)
    return {"bert": n_values(m.bert), "resnet": n_values(m.vision.resnet),
            "depth": n_values(m.vision.depth), "total": n_values(m)}

