"""AdamW, clipping, schedules and OptimConfig: hand-computed steps, optax and torch parity.

optax and torch are test-only references; the package itself never imports them.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import apply_overrides, from_dict, to_dict
from vln_jax.train import optim, schedules
from vln_jax.train.config import ConfigError, OptimConfig

_update = jax.jit(optim.update, static_argnames="cfg")  # one compile per config: fast tests


def _run(params, grads_seq, cfg):
    state = optim.init(params, cfg)
    stats_seq = []
    for g in grads_seq:
        params, state, stats = _update(g, state, params, cfg=cfg)
        stats_seq.append(stats)
    return params, state, stats_seq


# ---------------------------------------------------------------------------------------------
# Hand-computed steps
# ---------------------------------------------------------------------------------------------


def test_single_step_vector_and_matrix_by_hand():
    # lr = 0.1, b1 = 0.9, b2 = 0.999, eps = 1e-8, wd = 0.1, constant schedule, clip 40 (inactive).
    # Step 1 for any element with g != 0:
    #   m = (1 - b1) g = 0.1 g,  v = (1 - b2) g^2 = 0.001 g^2
    #   m_hat = m / (1 - 0.9) = g,  v_hat = v / (1 - 0.999) = g^2
    #   adam = g / (|g| + 1e-8) = sign(g) (to 2e-8, below float32 resolution here)
    # With g == 0: m = v = 0 and adam = 0 / (0 + eps) = 0.
    cfg = OptimConfig(lr=0.1, weight_decay=0.1, schedule="constant")
    params = {"b": jnp.array([1.0, -2.0]), "w": jnp.array([[1.0, 2.0], [3.0, 4.0]])}
    grads = {"b": jnp.array([0.5, -1.0]), "w": jnp.array([[0.1, -0.2], [0.3, 0.0]])}
    new, state, stats = _update(grads, optim.init(params, cfg), params, cfg=cfg)
    # Vector (ndim 1): never decayed.  b = [1, -2] - 0.1 * [1, -1] = [0.9, -1.9]
    np.testing.assert_allclose(new["b"], [0.9, -1.9], atol=1e-6, err_msg="vector step")
    # Matrix (ndim 2), decoupled decay: w <- w - lr * wd * w - lr * adam
    #   = 0.99 * [[1, 2], [3, 4]] - 0.1 * [[1, -1], [1, 0]]
    #   = [[0.99 - 0.1, 1.98 + 0.1], [2.97 - 0.1, 3.96 - 0]] = [[0.89, 2.08], [2.87, 3.96]]
    np.testing.assert_allclose(
        new["w"], [[0.89, 2.08], [2.87, 3.96]], atol=1e-6, err_msg="matrix step with decay"
    )
    # grad_norm = sqrt(0.25 + 1 + 0.01 + 0.04 + 0.09 + 0) = sqrt(1.39)
    np.testing.assert_allclose(stats["grad_norm"], math.sqrt(1.39), rtol=1e-6)
    assert float(stats["clip_scale"]) == 1.0 and float(stats["lr"]) == pytest.approx(0.1)
    assert int(state.step) == 1
    np.testing.assert_allclose(state.mu["b"], [0.05, -0.1], rtol=1e-6)
    np.testing.assert_allclose(state.nu["b"], [0.00025, 0.001], rtol=1e-5)

    # Without weight decay the matrix just moves by -lr * sign(g):
    #   [[1 - 0.1, 2 + 0.1], [3 - 0.1, 4 - 0]] = [[0.9, 2.1], [2.9, 4.0]]
    cfg0 = dataclasses.replace(cfg, weight_decay=0.0)
    new0, _, _ = _update(grads, optim.init(params, cfg0), params, cfg=cfg0)
    np.testing.assert_allclose(new0["w"], [[0.9, 2.1], [2.9, 4.0]], atol=1e-6, err_msg="no wd")
    np.testing.assert_allclose(new0["b"], [0.9, -1.9], atol=1e-6)


def test_two_steps_with_clipping_by_hand():
    # lr = 0.1, b1 = b2 = 0.5 (clean arithmetic), eps = 1e-8, clip_norm = 1, constant lr.
    cfg = OptimConfig(
        lr=0.1, betas=(0.5, 0.5), clip_norm=1.0, weight_decay=0.1, schedule="constant"
    )
    params = {"b": jnp.array([1.0, -2.0]), "w": jnp.array([[1.0, 2.0], [3.0, 4.0]])}
    # Step 1: g = b:[3, 0], w:[[0, 0], [0, -4]]; ||g|| = 5 > 1 -> scale 1/5:
    #   b: c = [0.6, 0];  w: c = [[0, 0], [0, -0.8]]
    #   m = 0.5 c, v = 0.5 c^2, bc1 = bc2 = 0.5 -> m_hat = c, v_hat = c^2, adam = sign(c)
    #   b1 = [1, -2] - 0.1 * [1, 0] = [0.9, -2.0]
    #   w1 = 0.99 * w - 0.1 * [[0, 0], [0, -1]] = [[0.99, 1.98], [2.97, 3.96 + 0.1 = 4.06]]
    g1 = {"b": jnp.array([3.0, 0.0]), "w": jnp.array([[0.0, 0.0], [0.0, -4.0]])}
    # Step 2: g = b:[0.3, 0.4], w: 0; ||g|| = 0.5 < 1 -> not clipped.
    #   b: m2 = 0.5 * [0.3, 0] + 0.5 * [0.3, 0.4] = [0.3, 0.2]
    #      v2 = 0.5 * [0.18, 0] + 0.5 * [0.09, 0.16] = [0.135, 0.08]
    #      bc1 = bc2 = 1 - 0.25 = 0.75: m_hat = [0.4, 0.26667], v_hat = [0.18, 0.106667]
    #      adam = [0.4 / 0.4242641, 0.2666667 / 0.3265986] = [0.9428090, 0.8164966]
    #      b2 = [0.9 - 0.0942809, -2.0 - 0.0816497] = [0.8057191, -2.0816497]
    #   w: m2 = 0.5 * m1 = [[0, 0], [0, -0.2]], v2 = 0.5 * v1 = [[0, 0], [0, 0.16]]
    #      m_hat = [[0, 0], [0, -0.26667]], v_hat = [[0, 0], [0, 0.21333]], sqrt = 0.4618802
    #      adam[1,1] = -0.2666667 / 0.4618802 = -0.5773503
    #      w2 = 0.99 * w1 - 0.1 * adam = [[0.9801, 1.9602], [2.9403, 4.0194 + 0.0577350]]
    g2 = {"b": jnp.array([0.3, 0.4]), "w": jnp.zeros((2, 2))}
    new, _, stats = _run(params, [g1, g2], cfg)
    np.testing.assert_allclose(new["b"], [0.8057191, -2.0816497], atol=1e-6, err_msg="b clip")
    np.testing.assert_allclose(
        new["w"], [[0.9801, 1.9602], [2.9403, 4.0771350]], atol=1e-6, err_msg="w clip"
    )
    # The logged norm is the pre-clip one.
    np.testing.assert_allclose([s["grad_norm"] for s in stats], [5.0, 0.5], rtol=1e-6)
    np.testing.assert_allclose([s["clip_scale"] for s in stats], [0.2, 1.0], rtol=1e-6)
    # Clipping matters: unclipped, step 2's b moment would be dominated by g1 = [3, 0].
    unclipped, _, _ = _run(params, [g1, g2], dataclasses.replace(cfg, clip_norm=None))
    assert abs(float(unclipped["b"][0]) - 0.8057191) > 1e-2


# ---------------------------------------------------------------------------------------------
# Masks and counts
# ---------------------------------------------------------------------------------------------


def _known_tree():
    return {
        "dense": {"w": jnp.zeros((3, 4)), "b": jnp.zeros((4,))},
        "ln": {"scale": jnp.ones((4,)), "bias": jnp.zeros((4,))},
        "conv": jnp.zeros((3, 3, 2, 8)),
        "temperature": jnp.zeros(()),
    }


def test_decay_mask_and_counts():
    mask = optim.decay_mask(_known_tree())
    assert mask == {
        "dense": {"w": True, "b": False},
        "ln": {"scale": False, "bias": False},
        "conv": True,
        "temperature": False,
    }
    # decayed: 3*4 + 3*3*2*8 = 12 + 144 = 156 elements in 2 tensors
    # not decayed: 4 + 4 + 4 + 1 = 13 elements in 4 tensors
    assert optim.param_counts(_known_tree()) == {
        "decayed": 156,
        "not_decayed": 13,
        "decayed_tensors": 2,
        "not_decayed_tensors": 4,
    }


def test_vectors_never_decay_with_zero_grads():
    # Zero gradients: Adam moves nothing, so only decay shows: matrices shrink by (1 - lr*wd).
    cfg = OptimConfig(lr=0.5, weight_decay=0.2, schedule="constant")
    params = jax.tree.map(lambda x: x + 1.0, _known_tree())
    zeros = jax.tree.map(jnp.zeros_like, params)
    new, _, _ = _update(zeros, optim.init(params, cfg), params, cfg=cfg)
    np.testing.assert_allclose(new["dense"]["w"], 0.9)
    np.testing.assert_allclose(new["conv"], 0.9)
    np.testing.assert_allclose(new["dense"]["b"], 1.0)
    np.testing.assert_allclose(new["ln"]["scale"], 2.0)
    np.testing.assert_allclose(new["temperature"], 1.0)


# ---------------------------------------------------------------------------------------------
# Parity with optax and torch over many steps
# ---------------------------------------------------------------------------------------------


def _random_problem(seed=0, n_steps=20):
    rng = np.random.default_rng(seed)
    params = {
        "emb": rng.normal(size=(5, 3)),
        "layer": {"w": rng.normal(size=(3, 4)), "b": rng.normal(size=(4,))},
        "norm": {"scale": 1.0 + 0.1 * rng.normal(size=(4,))},
        "conv": rng.normal(size=(2, 2, 1, 3)),
    }
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    grads_seq = []
    for i in range(n_steps):
        # Every other step far above the clip norm of 40, so clipping is exercised both ways.
        scale = 60.0 if i % 2 == 0 else 0.5
        grads_seq.append(
            jax.tree.map(
                lambda x, scale=scale: jnp.asarray(scale * rng.normal(size=x.shape), jnp.float32),
                params,
            )
        )
    return params, grads_seq


def test_matches_optax_20_steps():
    import optax

    cfg = OptimConfig(lr=1e-2, weight_decay=0.05, period=7)  # cosine_periodic, clip 40
    params, grads_seq = _random_problem()
    assert any(float(optim.global_norm(g)) > 40 for g in grads_seq)
    assert any(float(optim.global_norm(g)) < 40 for g in grads_seq)
    tx = optax.chain(
        optax.clip_by_global_norm(cfg.clip_norm),
        optax.adamw(
            lambda count: schedules.learning_rate(count, cfg),
            b1=cfg.betas[0],
            b2=cfg.betas[1],
            eps=cfg.eps,  # optax: eps outside the sqrt (eps_root=0), as here
            weight_decay=cfg.weight_decay,
            mask=optim.decay_mask,
        ),
    )
    ref, ref_state = params, tx.init(params)
    ours, state = params, optim.init(params, cfg)
    step = _update
    ref_update = jax.jit(tx.update)
    for i, g in enumerate(grads_seq):
        upd, ref_state = ref_update(g, ref_state, ref)
        ref = optax.apply_updates(ref, upd)
        ours, state, _ = step(g, state, ours, cfg=cfg)
        for path, a, b in zip(
            jax.tree_util.tree_leaves_with_path(ours),
            jax.tree.leaves(ours),
            jax.tree.leaves(ref),
            strict=True,
        ):
            np.testing.assert_allclose(
                a, b, atol=1e-6, rtol=0, err_msg=f"step {i} leaf {jax.tree_util.keystr(path[0])}"
            )
    # Also the opposite check: decay did something (a plain Adam would differ).
    assert float(jnp.abs(ours["emb"] - params["emb"]).max()) > 1e-3


def test_matches_torch_adamw_with_cosine_annealing_and_clip():
    import torch  # test extra: a missing reference fails, never skips
    cfg = OptimConfig(lr=1e-2, weight_decay=0.05, period=5)
    params, grads_seq = _random_problem(seed=1)
    mask = optim.decay_mask(params)
    leaves = jax.tree.leaves(params)
    mleaves = jax.tree.leaves(mask)
    tparams = [torch.tensor(np.asarray(x), dtype=torch.float64, requires_grad=True) for x in leaves]
    groups = [
        {"params": [t for t, m in zip(tparams, mleaves) if m], "weight_decay": cfg.weight_decay},
        {"params": [t for t, m in zip(tparams, mleaves) if not m], "weight_decay": 0.0},
    ]
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.period, eta_min=cfg.min_lr)
    ours, state = params, optim.init(params, cfg)
    for i, g in enumerate(grads_seq):
        for t, gl in zip(tparams, jax.tree.leaves(g)):
            t.grad = torch.tensor(np.asarray(gl), dtype=torch.float64)
        torch.nn.utils.clip_grad_norm_(tparams, cfg.clip_norm)  # divides by norm + 1e-6
        opt.step()
        sched.step()
        ours, state, stats = _update(g, state, ours, cfg=cfg)
        for j, (a, t) in enumerate(zip(jax.tree.leaves(ours), tparams)):
            np.testing.assert_allclose(
                a, t.detach().numpy(), atol=2e-6, rtol=0, err_msg=f"torch step {i} leaf {j}"
            )


# ---------------------------------------------------------------------------------------------
# Schedules
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("base_lr,t_max,eta_min", [(1e-5, 100, 0.0), (0.3, 7, 0.05)])
def test_cosine_periodic_matches_torch(base_lr, t_max, eta_min):
    import torch  # test extra: a missing reference fails, never skips
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=base_lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=t_max, eta_min=eta_min)
    ref = []
    for _ in range(300):  # the lr used by update i is the group's lr before sched.step()
        ref.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    lr_fn = jax.jit(lambda s: schedules.cosine_periodic(s, base_lr, t_max, eta_min))
    ours = np.array([float(lr_fn(jnp.int32(i))) for i in range(300)])
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-6 * base_lr, err_msg="vs torch")
    # Periodic: min at T, back to base at 2T (not held at min like a one-shot decay).
    assert ours[t_max] == pytest.approx(eta_min, abs=1e-6 * base_lr)
    assert ours[2 * t_max] == pytest.approx(base_lr, rel=1e-6)


def test_schedule_dispatch_warmup_cosine_matches_optax_and_large_steps():
    import optax

    cfg = OptimConfig(
        lr=1e-3, schedule="warmup_cosine", warmup_steps=10, total_steps=50, min_lr=1e-5
    )
    ref = optax.warmup_cosine_decay_schedule(0.0, 1e-3, 10, 50, end_value=1e-5)
    fn = jax.jit(lambda s: schedules.learning_rate(s, cfg))
    for s in range(0, 70):
        np.testing.assert_allclose(fn(s), ref(s), rtol=1e-5, atol=1e-10, err_msg=f"step {s}")
    assert float(fn(60)) == pytest.approx(1e-5)
    const = OptimConfig(schedule="constant", lr=3e-4)
    assert float(schedules.learning_rate(jnp.int32(12345), const)) == pytest.approx(3e-4)
    # The default (source work's) schedule stays exact far into training (integer reduction).
    d = OptimConfig()
    big = 10_000_000 + 37
    np.testing.assert_allclose(
        schedules.learning_rate(jnp.int32(big), d), schedules.learning_rate(37, d), rtol=1e-6
    )


# ---------------------------------------------------------------------------------------------
# jit consistency, compile once
# ---------------------------------------------------------------------------------------------


def test_jit_matches_eager_and_compiles_once():
    cfg = OptimConfig(lr=1e-2)
    params, grads_seq = _random_problem(seed=2, n_steps=6)
    traces = []

    def counted(g, s, p, cfg):
        traces.append(1)
        return optim.update(g, s, p, cfg)

    step = jax.jit(counted, static_argnames="cfg")
    pj, sj = params, optim.init(params, cfg)
    pe, se = params, optim.init(params, cfg)
    for g in grads_seq:
        pj, sj, stj = step(g, sj, pj, cfg=cfg)
        pe, se, ste = optim.update(g, se, pe, cfg)
    assert len(traces) == 1, "update retraced across steps"
    # Same math; XLA fusion may reassociate float32 ops (a few ulp on O(1) parameters, which
    # can be 1e-5 relative on a cancelling moment entry), hence the tolerances.
    for a, b in zip(jax.tree.leaves((pj, sj)), jax.tree.leaves((pe, se)), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    for k in ste:
        np.testing.assert_allclose(stj[k], ste[k], rtol=1e-4, err_msg=k)
    assert int(sj.step) == 6


def test_traced_mask_matches_static_mask():
    cfg = OptimConfig(lr=1e-2, weight_decay=0.1)
    params, grads_seq = _random_problem(seed=3, n_steps=2)
    static = optim.decay_mask(params)
    traced = jax.tree.map(jnp.asarray, static)
    f = jax.jit(optim.update, static_argnames="cfg")
    a, _, _ = f(grads_seq[0], optim.init(params, cfg), params, cfg=cfg, mask=traced)
    b, _, _ = optim.update(grads_seq[0], optim.init(params, cfg), params, cfg)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


def test_config_defaults_are_the_source_works():
    c = OptimConfig()
    assert (c.lr, c.betas, c.eps, c.weight_decay, c.clip_norm) == (
        1e-5,
        (0.9, 0.999),
        1e-8,
        0.01,
        40.0,
    )
    assert (c.schedule, c.period, c.min_lr) == ("cosine_periodic", 100, 0.0)
    hash(c)  # static jit argument


def test_runner_lr_per_preset():
    """The runners' default lr: the source's 1e-5 for paper, 3e-4 for the randomly initialised
    small preset (1e-5 leaves it predicting forward only; NOTES.md session 29)."""
    from vln_jax.model.navigator import PRESETS
    from vln_jax.train.config import PRESET_LR, default_lr

    assert default_lr("paper") == OptimConfig().lr == 1e-5 and default_lr("small") == 3e-4
    assert default_lr("small", "minilm") == 1e-5  # a pretrained encoder is fine-tuned at the source's lr
    assert set(PRESET_LR) == set(PRESETS)  # every navigator preset has one
    with pytest.raises(ConfigError, match=r"preset='tiny': must be one of \['paper', 'small'\]"):
        default_lr("tiny")


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"lr": 0.0}, "optim.lr"),
        ({"lr": float("nan")}, "optim.lr"),
        ({"betas": (0.9, 1.0)}, r"optim.betas\[1\]"),
        ({"betas": (0.9,)}, "optim.betas"),
        ({"eps": 0.0}, "optim.eps"),
        ({"weight_decay": -0.1}, "optim.weight_decay"),
        ({"clip_norm": 0.0}, "optim.clip_norm"),
        ({"schedule": "step"}, "optim.schedule"),
        ({"period": 0}, "optim.period"),
        ({"min_lr": 1.0}, "optim.min_lr"),
        ({"schedule": "warmup_cosine"}, "optim.total_steps"),
        ({"schedule": "warmup_cosine", "warmup_steps": 10, "total_steps": 10}, "optim.total_steps"),
        ({"warmup_steps": 5}, "optim.warmup_steps"),
        ({"warmup_steps": -1, "schedule": "warmup_cosine", "total_steps": 5}, "optim.warmup_steps"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        OptimConfig(**kwargs)


def test_config_overrides_and_json_round_trip():
    c = apply_overrides(OptimConfig(), ["--lr", "3e-4", "betas=0.8,0.95", "clip_norm=none"])
    assert (c.lr, c.betas, c.clip_norm) == (3e-4, (0.8, 0.95), None)
    import json

    assert from_dict(OptimConfig, json.loads(json.dumps(to_dict(c)))) == c


def test_package_does_not_import_optax_or_torch():
    # Static check of every import in vln_jax/train (cheaper than a fresh interpreter; the
    # modules import only jax, numpy and vln_jax.config / vln_jax.train).
    import ast
    import pathlib

    import vln_jax.train

    for path in pathlib.Path(vln_jax.train.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad = [n for n in names if n.split(".")[0] in ("optax", "torch")]
            assert not bad, f"{path.name} imports {bad}: optax/torch are test-only references"
