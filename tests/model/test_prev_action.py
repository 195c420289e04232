"""The previous-action input (``navigator.prev_action``): the shift of executed actions, the
embedding added to the recurrent state (hand-checked), params shared with the plain model, the
stepwise API with its own previous actions equal to the teacher-forced ``apply`` for the plain
and a memory variant, what the input changes (not the first step, every later one), the errors,
and old checkpoints (no field) loading as models without it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import ConfigError
from vln_jax.model import navigator
from vln_jax.model.config import replace as lang_replace
from vln_jax.train import checkpoint, loop

T = 5


def tiny(prev_action: bool = True, memory: str = "none") -> navigator.NavigatorConfig:
    base = navigator.preset("small")  # made tinier: XLA:CPU compile time dominates this file
    vision = base.vision.replace(image_height=32, image_width=32, resnet_stem_width=8, resnet_depths=(1, 1),
                                 resnet_widths=(8, 16), depth_height=32, depth_width=32, depth_channels=(8, 8),
                                 depth_out=16)
    return dataclasses.replace(base, lxrt_layers=1, visual_dropout=0.0, vision=vision, num_actions=4,
                               language=lang_replace(base.language, num_layers=1), memory=memory,
                               prev_action=prev_action)


def inputs(cfg: navigator.NavigatorConfig, seed: int = 0):
    """ids [L], mask [L], rgb [T, h, w, 3], depth [T, dh, dw, 1]; frames 2 and 3 are the same
    (the robot stood still: a Stop at step 2)."""
    vc = cfg.vision
    k = jax.random.split(jax.random.key(seed), 2)
    ids = np.zeros(cfg.language.max_len, np.int32)
    ids[:5] = [2, 10, 11, 12, 3]
    rgb = jax.random.normal(k[0], (T, vc.image_height, vc.image_width, 3))
    depth = jax.random.uniform(k[1], (T, vc.depth_height, vc.depth_width, 1))
    rgb, depth = rgb.at[3].set(rgb[2]), depth.at[3].set(depth[2])
    return jnp.asarray(ids), jnp.asarray(ids > 0), rgb, depth


ACTIONS = np.array([0, 2, 3, 0, 1], np.int32)  # executed: forward, right, stop, forward, left


def stepwise_logits(params, cfg, ids, mask, rgb, depth):  # noqa: ANN001, ANN201
    """[T, A]: the closed loop's view, :func:`navigator.memory_step` one step at a time, fed the
    raw previous action of ``ACTIONS`` ("none" first), jitted."""
    @jax.jit
    def run(p):  # noqa: ANN001, ANN202
        lang = navigator.encode_language(p, ids, mask, cfg)
        vis = navigator.visual_tokens(p, rgb, depth, cfg)  # [T, H]
        c, prev_a, out = navigator.init_carry(lang, cfg), jnp.int32(cfg.num_actions), []
        for t in range(T):
            c, logits, _ = navigator.memory_step(p, c, vis[t], lang, mask, cfg, prev_action=prev_a)
            out.append(logits)
            prev_a = jnp.asarray(ACTIONS[t])
        return jnp.stack(out)

    return run(params)


def test_previous_actions_shift_in_none_first():
    got = navigator.previous_actions(jnp.array([[0, 3, 1], [2, 2, 0]]), 4)
    np.testing.assert_array_equal(np.asarray(got), [[4, 0, 3], [4, 2, 2]])
    assert got.dtype == jnp.int32


def test_params_shared_with_the_plain_model_plus_one_table():
    p = navigator.init(jax.random.key(3), tiny(True))
    q = navigator.init(jax.random.key(3), tiny(False))
    assert set(p) - set(q) == {"prev_action"}
    h = tiny().language.hidden_size
    assert p["prev_action"].shape == (5, h)  # 4 actions + "none"
    # on the scale of the state it is added to (a LayerNorm output), not BERT's 0.02: at that
    # scale a CPU pilot's navigator learned nothing from it in 300 steps (NOTES.md, session 43)
    assert 0.7 < float(jnp.std(p["prev_action"])) < 1.3
    jax.tree.map(np.testing.assert_array_equal, {k: p[k] for k in q}, q)


def test_condition_state_adds_the_row_of_the_previous_action():
    params = {"prev_action": jnp.arange(3 * 4, dtype=jnp.float32).reshape(3, 4)}
    state = jnp.array([1.0, -1.0, 0.5, 0.0])
    got = navigator.condition_state(params, state, jnp.int32(2))
    np.testing.assert_array_equal(np.asarray(got), [9.0, 8.0, 10.5, 11.0])  # state + row 2 = [8, 9, 10, 11]
    assert navigator.condition_state(params, state, None) is state


@pytest.mark.parametrize("memory", ["none", "topological"])
def test_stepwise_with_its_previous_actions_equals_apply(memory):
    cfg = tiny(True, memory)
    params = navigator.init(jax.random.key(1), cfg)
    ids, mask, rgb, depth = inputs(cfg)
    prev = navigator.previous_actions(jnp.asarray(ACTIONS), cfg.num_actions)  # [T]
    want = jax.jit(lambda p, a: navigator.apply(p, ids, mask, rgb, depth, cfg, prev_actions=a).logits)
    ref = np.asarray(want(params, prev))
    np.testing.assert_allclose(np.asarray(stepwise_logits(params, cfg, ids, mask, rgb, depth)), ref,
                               rtol=1e-5, atol=1e-6)
    # the input matters from the second step on: another action before step 1 leaves step 0
    # and changes every later step
    other = np.asarray(want(params, prev.at[1].set(3)))
    np.testing.assert_array_equal(other[0], ref[0])
    assert np.abs(other[1:] - ref[1:]).max(axis=-1).min() > 1e-6


def test_errors_name_the_argument():
    cfg = tiny(True)
    params = jax.eval_shape(lambda k: navigator.init(k, cfg), jax.random.key(0))
    ids, mask, rgb, depth = inputs(cfg)
    with pytest.raises(ValueError, match="prev_action=True and needs prev_actions"):
        jax.eval_shape(lambda p: navigator.apply(p, ids, mask, rgb, depth, cfg), params)
    with pytest.raises(ValueError, match=r"prev_actions has shape \(4,\)"):
        jax.eval_shape(lambda p: navigator.apply(p, ids, mask, rgb, depth, cfg, prev_actions=jnp.zeros(4, jnp.int32)),
                       params)
    plain = tiny(False)
    with pytest.raises(ValueError, match="prev_action=False"):
        jax.eval_shape(lambda p: navigator.apply(p, ids, mask, rgb, depth, plain, prev_actions=jnp.zeros(T, jnp.int32)),
                       params)
    lang = jnp.zeros((cfg.language.max_len, cfg.language.hidden_size))
    with pytest.raises(ValueError, match="prev_action missing"):
        navigator.memory_step(params, navigator.init_carry(lang, cfg), lang[0], lang, mask, cfg)
    with pytest.raises(ConfigError, match="navigator.prev_action=1"):
        dataclasses.replace(cfg, prev_action=1)


def test_batch_previous_actions_are_the_executed_ones_when_recorded():
    b = {"actions": jnp.array([[0, 1, 3]]), "executed": jnp.array([[2, 2, 0]])}
    np.testing.assert_array_equal(np.asarray(loop.batch_prev_actions(b, tiny(True))), [[4, 2, 2]])
    np.testing.assert_array_equal(np.asarray(loop.batch_prev_actions({"actions": b["actions"]}, tiny(True))),
                                  [[4, 0, 1]])
    assert loop.batch_prev_actions(b, tiny(False)) is None


def test_old_checkpoints_are_models_without_it_and_a_mismatch_is_refused():
    old = dataclasses.asdict(tiny(False))
    del old["prev_action"]  # a checkpoint written before the field
    assert loop.with_added_defaults(old)["prev_action"] is False
    loop.check_checkpoint({"navigator": old}, tiny(False), None, "ckpt")
    with pytest.raises(checkpoint.CheckpointError, match="prev_action"):
        loop.check_checkpoint({"navigator": old}, tiny(True), None, "ckpt")


def test_train_navigator_flag_sets_the_config(tmp_path, monkeypatch):
    from experiments import train_navigator

    seen = []

    class Stop(Exception):
        pass

    def fake_train(cfg, *a, **kw):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(cfg.prev_action)
        raise Stop

    monkeypatch.setattr(loop, "train", fake_train)
    for flags in ([], ["--prev-action"]):
        with pytest.raises(Stop):
            train_navigator.main(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), *flags])
    assert seen == [False, True]


def test_dagger_checkpoints_from_before_the_field_resume_without_it():
    from vln_jax.train import dagger as D

    old = {"navigator": {"memory": "none"}, "dagger": {"iterations": 10}}
    D.check_resume_config(old, {"navigator": {"memory": "none", "prev_action": False}, "dagger": {"iterations": 10}},
                          "ck")
    with pytest.raises(checkpoint.CheckpointError, match="prev_action"):
        D.check_resume_config(old, {"navigator": {"memory": "none", "prev_action": True},
                                    "dagger": {"iterations": 10}}, "ck")


def test_stop_feed_maps_every_other_action_to_none():
    cfg = dataclasses.replace(tiny(True), prev_action_feed="stop")
    prev = jnp.array([4, 0, 3, 1, 2, 3], jnp.int32)  # none, F, Stop, L, R, Stop
    got = navigator.fed_previous_actions(prev, cfg)
    np.testing.assert_array_equal(np.asarray(got), [4, 4, 3, 4, 4, 4 - 1])
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(navigator.fed_previous_actions(got, cfg)), np.asarray(got))  # idempotent
    assert navigator.fed_previous_actions(prev, tiny(True)) is prev and navigator.fed_previous_actions(None, cfg) is None


def test_stop_feed_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="navigator.prev_action_feed='stop' needs navigator.prev_action=true"):
        dataclasses.replace(tiny(False), prev_action_feed="stop")
    with pytest.raises(ConfigError, match=r"prev_action_feed='stop' needs the Stop action \(num_actions=4\); got num_actions=3"):
        dataclasses.replace(tiny(True), num_actions=3, prev_action_feed="stop")
    with pytest.raises(ConfigError, match="prev_action_feed"):
        dataclasses.replace(tiny(True), prev_action_feed="turns")


@pytest.mark.parametrize("memory", ["none", "topological"])
def test_stop_feed_stepwise_equals_apply_and_only_a_stop_matters(memory):
    """Fed only "was it a Stop": stepwise (raw previous actions in) equals apply; replacing a
    non-Stop previous action by another non-Stop changes nothing, by a Stop changes the step."""
    cfg = dataclasses.replace(tiny(True, memory), prev_action_feed="stop")
    params = navigator.init(jax.random.key(1), cfg)
    ids, mask, rgb, depth = inputs(cfg)
    prev = navigator.previous_actions(jnp.asarray(ACTIONS), cfg.num_actions)  # [4, 0, 2, 3, 0]
    want = jax.jit(lambda p, a: navigator.apply(p, ids, mask, rgb, depth, cfg, prev_actions=a).logits)
    ref = np.asarray(want(params, prev))
    np.testing.assert_allclose(np.asarray(stepwise_logits(params, cfg, ids, mask, rgb, depth)), ref,
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(want(params, prev.at[1].set(1).at[2].set(1))), ref)  # F, R -> L, L
    stop_before_1 = np.asarray(want(params, prev.at[1].set(3)))
    np.testing.assert_array_equal(stop_before_1[0], ref[0])
    assert np.abs(stop_before_1[1:] - ref[1:]).max(axis=-1).min() > 1e-6


def test_closed_loop_agent_feeds_the_stop_only_input():
    """The plain navigator's closed-loop step (``closed_loop.navigator_agent``): under the Stop
    feed the decision after a forward move equals the one after a turn; after every action
    they differ."""
    from vln_jax.eval import closed_loop as cl

    ids, mask, _, _ = inputs(tiny(True))
    ep = type("Ep", (), {"ids": ids, "lang_mask": mask})()
    key = jax.random.key(4)
    frame = type("Frame", (), {"rgb": jax.random.randint(key, (48, 48, 3), 0, 255).astype(jnp.uint8),
                               "depth": jax.random.uniform(key, (48, 48), minval=0.5, maxval=4.0)})()
    state = type("State", (), {"frame": frame})()

    def probs_after(cfg, prev):  # noqa: ANN001, ANN202
        params = navigator.init(jax.random.key(5), dataclasses.replace(cfg, prev_action_feed="all"))
        agent = cl.navigator_agent(cfg, long_horizon=True)
        h, lang, m, _ = agent.init(params, ep)
        return np.asarray(agent.act(params, (h, lang, m, jnp.int32(prev)), state, key)[1])

    stop_only = dataclasses.replace(tiny(True), prev_action_feed="stop")
    np.testing.assert_array_equal(probs_after(stop_only, 0), probs_after(stop_only, 1))  # F vs L: both "none"
    assert np.abs(probs_after(stop_only, 0) - probs_after(stop_only, 3)).max() > 1e-6
    assert np.abs(probs_after(tiny(True), 0) - probs_after(tiny(True), 1)).max() > 1e-6


def test_train_navigator_stop_feed_flag_and_old_configs():
    from experiments import train_navigator

    seen = []

    class Stop(Exception):
        pass

    def fake_train(cfg, *a, **kw):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append((cfg.prev_action, cfg.prev_action_feed))
        raise Stop

    import tempfile

    with tempfile.TemporaryDirectory() as d, pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "train", fake_train)
        for flags in (["--prev-action"], ["--prev-action", "stop"], ["--prev-action", "all"]):
            with pytest.raises(Stop):
                train_navigator.main(["--data", d + "/d", "--out", d + "/o", "--num-actions", "4", *flags])
        # a 3-action (R2R) navigator has no Stop to feed: refused before training
        assert train_navigator.main(["--data", d + "/d", "--out", d + "/o", "--num-actions", "3",
                                     "--prev-action", "stop"]) == 2
    assert seen == [(True, "all"), (True, "stop"), (True, "all")]
    old = dataclasses.asdict(tiny(True))
    del old["prev_action_feed"]  # a checkpoint written in session 43
    assert loop.with_added_defaults(old)["prev_action_feed"] == "all"
    loop.check_checkpoint({"navigator": old}, tiny(True), None, "ckpt")
    with pytest.raises(checkpoint.CheckpointError, match="prev_action_feed"):
        loop.check_checkpoint({"navigator": old}, dataclasses.replace(tiny(True), prev_action_feed="stop"), None, "ckpt")


def test_dagger_checkpoints_from_before_the_feed_resume_fed_every_action():
    from vln_jax.train import dagger as D

    s43 = {"navigator": {"memory": "none", "prev_action": True}, "dagger": {"iterations": 10}}
    now = {"navigator": {"memory": "none", "prev_action": True, "prev_action_feed": "all"}, "dagger": {"iterations": 10}}
    D.check_resume_config(s43, now, "ck")
    with pytest.raises(checkpoint.CheckpointError, match="prev_action_feed"):
        D.check_resume_config(s43, {**now, "navigator": {**now["navigator"], "prev_action_feed": "stop"}}, "ck")
