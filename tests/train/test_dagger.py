"""On-policy imitation (vln_jax.train.dagger): schedules, the aggregation buffer, and a tiny
DAgger run on CPU whose aggregated data holds the expert's labels for the states the student
visited (labels re-derived from the recorded poses, executed actions checked per beta, the
student's choices re-derived by teacher forcing on the recorded frames), then a few training
steps on the buffer lower its loss; a run stopped by SIGTERM resumes exactly, and a corrupt
checkpointed buffer is named."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import helpers
from tests.helpers import GEO, standing_policy
from vln_jax.config import CameraConfig, ConfigError, PhysicsConfig
from vln_jax.eval import closed_loop as cl
from vln_jax.locomotion import env as loco_env
from vln_jax.locomotion import policy as loco_policy
from vln_jax.model import navigator
from vln_jax.model.config import replace as lang_replace
from vln_jax.nav import env as nav
from vln_jax.nav import expert
from vln_jax.sim_jit import sim_jit
from vln_jax.train import checkpoint, loop
from vln_jax.train import dagger as D
from vln_jax.train.config import OptimConfig
from vln_jax.world import camera, geodesic, physics, render

CAM = CameraConfig(width=16, height=16)
T = 4  # decisions per rollout
PICK = D.pick_from_inputs(2)  # one object for every run here: their rollouts compile once (dagger.phase_rollout)
SHIPPED = os.path.join(os.path.dirname(__file__), "..", "..", "data", "policies", "go2_joystick", "policy.npz")


# ---------------------------------------------------------------------------------------------
# Schedules and config
# ---------------------------------------------------------------------------------------------


def test_beta_sequence_and_plans():
    c = D.DaggerConfig(iterations=4, beta0=1.0, beta_decay=0.5)
    np.testing.assert_allclose(D.betas(c), [1.0, 0.5, 0.25, 0.125])
    # 0 ** 0 = 1: beta_decay=0 is "expert at iteration 0, student afterwards"
    np.testing.assert_allclose(D.betas(dataclasses.replace(c, beta0=0.8, beta_decay=0.0)), [0.8, 0, 0, 0])
    np.testing.assert_allclose(D.betas(dataclasses.replace(c, beta_decay=1.0)), [1, 1, 1, 1])

    p = D.plan(c)
    assert [ph.kind for ph in p] == ["dagger"] * 4
    assert [ph.beta for ph in p] == [1.0, 0.5, 0.25, 0.125]

    alt = D.plan(dataclasses.replace(c, schedule="alternating", iterations=3))
    assert [ph.kind for ph in alt] == ["supervised", "imitation"] * 3
    assert [ph.beta for ph in alt] == [None, 1.0, None, 0.5, None, 0.25]
    assert [ph.index for ph in alt] == [0, 0, 1, 1, 2, 2]

    two = D.plan(dataclasses.replace(c, schedule="two_stage", iterations=2, pretrain_steps=3))
    assert [ph.kind for ph in two] == ["supervised"] * 3 + ["dagger"] * 2
    assert [ph.beta for ph in two] == [None, None, None, 1.0, 0.5]
    assert [ph.index for ph in two] == [0, 1, 2, 0, 1]


@pytest.mark.parametrize("field,value", [("beta0", 1.5), ("beta_decay", -0.1), ("schedule", "dagger2"),
                                         ("buffer_mode", "fifo"), ("iterations", 0), ("rollout_batch", 0),
                                         ("student", "argmax"), ("temperature", 0.0), ("frame_dtype", "int8"),
                                         ("decisions", 0), ("matmul_precision", "tf32")])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"dagger\.{field}="):
        D.DaggerConfig(**{field: value})


def test_cli_rejects_bad_values_before_any_work(tmp_path, capsys):
    from experiments import train_dagger

    out = tmp_path / "run"
    rc = train_dagger.main(["--data", str(tmp_path / "nope"), "--out", str(out), "--beta0", "2", "--no-progress"])
    assert rc == 2 and "dagger.beta0=2.0" in capsys.readouterr().err
    rc = train_dagger.main(["--data", str(tmp_path / "nope"), "--out", str(out), "--beta-decay", "x"])
    assert rc == 2 and "dagger.beta_decay" in capsys.readouterr().err
    rc = train_dagger.main(["--data", str(tmp_path / "nope"), "--out", str(out), "--schedule", "two_stage",
                            "--pretrain-steps", "0"])
    assert rc == 2 and "dagger.pretrain_steps=0" in capsys.readouterr().err
    rc = train_dagger.main(["--data", str(tmp_path / "nope"), "--out", str(out)])
    assert rc == 2 and "nope" in capsys.readouterr().err, "a missing dataset is named"
    assert not out.exists(), "nothing written on bad input"


def test_supervised_batches_from_stored_arrays_equal_the_device_buffer(tmp_path):
    """The alternating / two-stage schedules' supervised steps draw from the stored episodes'
    EpisodeArrays (raw frames, preprocessed per batch) the batch a device buffer of the same
    episodes gives for the same key, so no device copy of the stored set is needed."""
    from vln_jax.data.go2_matterport import Go2Episode
    from vln_jax.model.tokenizer import Tokenizer, train_vocab
    from vln_jax.model.vision_config import vision_preset
    from vln_jax.train import data as data_mod

    rng = np.random.default_rng(3)
    names = ("Move forward", "Turn left", "Turn right")
    eps = [Go2Episode(f"/d/ep_{i}", f"walk {i} steps", tuple(names[j % 3] for j in range(t)),
                      rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8),
                      rng.uniform(0.5, 3.0, (t, 16, 16)).astype(np.float32))
           for i, t in enumerate((3, 1, 4, 2, 4))]
    tok = Tokenizer.from_vocab(train_vocab([e.instruction for e in eps], 60, str(tmp_path / "vocab.txt")))
    vc = vision_preset("small")
    arr = data_mod.encode_episodes(eps, tok, vc, max_len=16)
    buf = D.buffer_from_arrays(arr)
    assert int(buf.size) == 5 and buf.data["rgb"].shape == (5, 4, vc.image_height, vc.image_width, 3)
    for seed in range(3):
        key = jax.random.key(seed)
        a, ka = D.supervised_batch(buf, key, 6, vc)
        b, kb = D.supervised_batch(arr, key, 6, vc)
        assert sorted(a) == sorted(b) == sorted(D.TRAIN_KEYS)
        for k in D.TRAIN_KEYS:
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
        np.testing.assert_array_equal(jax.random.key_data(ka), jax.random.key_data(kb))
    assert np.asarray(a["valid"]).sum() > 0


def test_two_stage_needs_pretraining():
    with pytest.raises(ConfigError, match=r"dagger\.pretrain_steps=0"):
        D.DaggerConfig(schedule="two_stage", pretrain_steps=0)


# ---------------------------------------------------------------------------------------------
# Buffer
# ---------------------------------------------------------------------------------------------


def _rows(tags):
    tags = np.asarray(tags, np.int32)
    n = len(tags)
    return {"ids": jnp.asarray(tags[:, None]), "valid": jnp.ones((n, 2), bool),
            "rgb": jnp.asarray(np.broadcast_to(tags[:, None, None, None, None], (n, 2, 2, 2, 3)).astype(np.float32))}


def _held(buf):
    return np.asarray(buf.data["ids"][:, 0]).tolist()


def test_ring_buffer_keeps_the_newest():
    key = jax.random.key(0)
    buf = D.buffer_init(_rows([0]), 3)
    assert int(buf.size) == 0 and int(buf.seen) == 0
    buf = D.buffer_add(buf, _rows([10, 11]), key, "ring")
    assert _held(buf) == [10, 11, 0] and int(buf.size) == 2
    buf = D.buffer_add(buf, _rows([12, 13]), key, "ring")  # 13 wraps into slot 0
    assert _held(buf) == [13, 11, 12] and int(buf.size) == 3 and int(buf.seen) == 4
    # a batch larger than the buffer: offers 4..8 go to slots 1, 2, 0, 1, 2; the last ones win
    buf = D.buffer_add(buf, _rows([14, 15, 16, 17, 18]), key, "ring")
    assert _held(buf) == [16, 17, 18] and int(buf.seen) == 9
    np.testing.assert_array_equal(np.asarray(buf.data["rgb"][:, 0, 0, 0, 0]), [16, 17, 18])


def test_reservoir_fills_in_order_then_samples_uniformly():
    key = jax.random.key(1)
    buf = D.buffer_init(_rows([0]), 3)
    buf = D.buffer_add(buf, _rows([10, 11]), key, "reservoir")
    assert _held(buf) == [10, 11, 0]
    buf = D.buffer_add(buf, _rows([12, 13, 14, 15]), jax.random.key(2), "reservoir")
    held = _held(buf)
    assert int(buf.size) == 3 and int(buf.seen) == 6
    assert len(set(held)) == 3 and set(held) <= set(range(10, 16))

    # Algorithm R: after N offers every episode is held with probability C / N (here 2 / 10),
    # also when several arrive in one batch (sequential semantics within the batch)
    def trial(k):
        b = D.buffer_init({"ids": jnp.zeros((1, 1), jnp.int32)}, 2)
        for j, (lo, hi) in enumerate(((0, 3), (3, 6), (6, 10))):
            b = D._buffer_add(b, {"ids": jnp.arange(lo, hi, dtype=jnp.int32)[:, None]}, jax.random.fold_in(k, j),
                              "reservoir")
        return jax.nn.one_hot(b.data["ids"][:, 0], 10).sum(0)  # [10] held indicator

    freq = np.asarray(jax.jit(jax.vmap(trial))(jax.random.split(jax.random.key(3), 4000))).mean(0)
    np.testing.assert_allclose(freq, 0.2, atol=0.03)  # 4000 trials: std 0.0063 per item
    np.testing.assert_allclose(freq.sum(), 2.0, atol=1e-6)  # two distinct episodes every time


def test_buffer_sample_frames_and_empty():
    buf = D.buffer_init(_rows([0]), 4, frame_dtype="bfloat16")
    assert buf.data["rgb"].dtype == jnp.bfloat16 and buf.data["ids"].dtype == jnp.int32
    s = D.buffer_sample(buf, jax.random.key(0), 5)
    assert s["rgb"].dtype == jnp.float32 and not np.any(np.asarray(s["valid"])), "empty buffer: nothing valid"
    buf = D.buffer_add(buf, _rows([7, 8]), jax.random.key(0), "reservoir")
    s = D.buffer_sample(buf, jax.random.key(1), 64)
    assert set(np.asarray(s["ids"][:, 0]).tolist()) <= {7, 8}, "only filled rows are drawn"
    assert np.all(np.asarray(s["valid"]))
    np.testing.assert_array_equal(np.asarray(s["rgb"][:, 0, 0, 0, 0]), np.asarray(s["ids"][:, 0], np.float32))
    with pytest.raises(ValueError, match="keys"):
        D.buffer_add(buf, {"ids": jnp.zeros((1, 1), jnp.int32)}, jax.random.key(0), "ring")


# ---------------------------------------------------------------------------------------------
# A tiny DAgger run (closed loop in MJX)
# ---------------------------------------------------------------------------------------------


def _policy():
    """The shipped walking policy (student and expert trajectories then differ), else standing."""
    try:
        params, meta = loco_policy.load_policy(SHIPPED, obs_size=loco_env.OBS_SIZE)
        return params, float(meta.get("action_scale", 0.5))
    except (loco_policy.PolicyFileError, OSError):
        return standing_policy(), 0.5


@pytest.fixture(scope="module")
def setup():
    g = helpers.goal_house(2)  # house 2, goal field to its first object (tests/helpers.py)
    starts = helpers.far_starts(g, yaw=lambda i: 1.2 * i + 0.4)
    base = navigator.preset("small")  # made tinier: XLA:CPU compile time dominates this file
    vision = base.vision.replace(image_height=32, image_width=32, resnet_stem_width=8, resnet_depths=(1, 1),
                                 resnet_widths=(8, 16), depth_height=32, depth_width=32, depth_channels=(8, 8),
                                 depth_out=16)
    ncfg = dataclasses.replace(base, lxrt_layers=1, visual_dropout=0.0, vision=vision,
                               language=lang_replace(base.language, num_layers=1))
    ids = np.zeros((2, ncfg.language.max_len), np.int32)
    ids[:, :5] = [2, 10, 11, 12, 3]
    ids[1, 1] = 20
    eps = helpers.two_episodes(g, starts, ids)
    policy, scale = _policy()
    env = nav.NavEnv(physics.make_world(PhysicsConfig()), policy,
                     nav.NavConfig(camera=CAM, max_control_steps=20 * T, action_scale=scale))
    return env, eps, ncfg


# two DAgger iterations, beta 1 then 0, 2 episodes each, into a 4-episode reservoir
DCFG = D.DaggerConfig(iterations=2, beta0=1.0, beta_decay=0.0, rollout_batch=2, decisions=T, buffer_capacity=4,
                      train_steps=2, batch_size=2, ckpt_every=1, seed=0)
OCFG = OptimConfig(lr=1e-3, schedule="constant")


def _train(setup, out, dcfg=DCFG, **kw):
    env, eps, ncfg = setup
    return D.train(dcfg, ncfg, OCFG, env, eps, PICK, str(out), progress=False, log=kw.pop("log", lambda s: None), **kw)


@pytest.fixture(scope="module")
def run(setup, tmp_path_factory):
    """The uninterrupted run of DCFG."""
    env, eps, ncfg = setup
    out = str(tmp_path_factory.mktemp("dagger"))
    return env, eps, ncfg, OCFG, out, _train(setup, out)


def test_run_writes_log_plot_and_checkpoints(run):
    _, _, ncfg, ocfg, out, res = run
    with open(os.path.join(out, D.LOG_FILE)) as f:
        recs = [json.loads(ln) for ln in f]
    assert [r["kind"] for r in recs] == ["dagger", "dagger"]
    assert [r["beta"] for r in recs] == [1.0, 0.0]
    assert [r["buffer_size"] for r in recs] == [2, 4]
    assert [r["updates"] for r in recs] == [2, 4]
    assert recs[0]["expert_fraction"] == 1.0 and recs[1]["expert_fraction"] == 0.0
    assert recs[0]["rollout_n_valid"] == 2 * T and all(np.isfinite(r["loss"]) for r in recs)
    assert os.path.isfile(os.path.join(out, "loss.png"))
    with open(os.path.join(out, "config.json")) as f:
        assert json.load(f)["dagger"]["schedule"] == "dagger"
    ck = checkpoint.latest(os.path.join(out, "checkpoints"))
    params, _, cfg, extra = checkpoint.load(ck, res["params"], res["opt_state"])
    assert extra["phase"] == 2 and extra["updates"] == 4 and cfg["navigator"] == json.loads(json.dumps(dataclasses.asdict(ncfg)))
    jax.tree.map(np.testing.assert_array_equal, params, jax.device_get(res["params"]))
    assert res["resumed_from"] is None
    assert sorted(checkpoint.attachments(ck)) == [D.BUFFER_FILE, D.LOG_FILE]


def test_buffer_holds_expert_labels_of_student_visited_states(run):
    env, eps, ncfg, _, out, res = run
    buf = jax.device_get(res["buffer"])
    d = buf.data
    assert int(buf.size) == 4 and int(buf.seen) == 4
    it = np.asarray(d["iteration"])
    np.testing.assert_array_equal(it, [0, 0, 1, 1])  # reservoir fills in order below capacity
    assert set(D.TRAIN_KEYS) <= set(d)
    assert d["rgb"].shape == (4, T, ncfg.vision.image_height, ncfg.vision.image_width, 3)
    assert d["depth"].shape == (4, T, ncfg.vision.depth_height, ncfg.vision.depth_width, 1)
    valid = np.asarray(d["valid"])
    assert valid.all(), "no episode ends within T decisions here"
    labels, executed = np.asarray(d["actions"]), np.asarray(d["executed"])
    frm, stu = np.asarray(d["from_expert"]), np.asarray(d["student"])
    ep = np.asarray(d["episode"])

    # 1. every stored label is the expert's action re-planned from the recorded pose
    ecfg = expert.ExpertConfig()

    def label(e, sub, pos, quat):
        grid = geodesic.Grid(free=eps.free[e], origin=geodesic.grid_origin(jax.tree.map(lambda x: jnp.asarray(x)[e], eps.scene), GEO))
        a = expert.expert_action(eps.fields[e, sub], grid, pos, quat, ecfg, GEO, with_stop=False)
        return jnp.asarray(D.ENV_TO_NAVIGATOR)[a]

    want = jax.jit(jax.vmap(jax.vmap(label, in_axes=(None, 0, 0, 0))))(
        jnp.asarray(ep), jnp.asarray(d["subtask"]), jnp.asarray(d["pos"]), jnp.asarray(d["quat"]))
    np.testing.assert_array_equal(labels, np.asarray(want))

    # 2. beta = 1 (iteration 0): the expert drove; beta = 0 (iteration 1): the student drove
    assert frm[it == 0].all() and not frm[it == 1].any()
    np.testing.assert_array_equal(executed[it == 0], labels[it == 0])
    np.testing.assert_array_equal(executed[it == 1], stu[it == 1])
    np.testing.assert_array_equal(executed, np.where(frm, labels, stu))

    # 3. the student's decisions under beta = 0 are the params' own (greedy) choices: teacher
    # forcing the iteration-1 rollout's params (checkpoint after phase 1) on the stored frames
    # reproduces them; and the student left the expert's actions, so these states are its own
    ck1 = os.path.join(out, "checkpoints", "ckpt_00000001")
    p1, _, _, _ = checkpoint.load(ck1, res["params"], res["opt_state"])
    greedy = np.asarray(jnp.argmax(D.buffer_eval(p1, res["buffer"], ncfg, 4)["logits"], -1))
    np.testing.assert_array_equal(executed[it == 1], greedy[it == 1])
    assert np.any(executed[it == 1] != labels[it == 1]), "the student deviated from the expert somewhere"

    # 4. the stored frame of a student-visited state is the observation at its recorded pose
    i, t = 2, T - 1
    scene = jax.tree.map(lambda x: x[int(ep[i])], eps.scene)

    @sim_jit  # one compile (eager op-by-op rendering is several times slower on CPU)
    def frame(p, q):
        cp, cq = camera.camera_pose(p, q, CAM.mount)
        return cl.navigator_frame_inputs(render.render(scene, cp, cq, CAM), ncfg)

    r, dp = frame(jnp.asarray(d["pos"][i, t]), jnp.asarray(d["quat"][i, t]))
    np.testing.assert_allclose(np.asarray(d["rgb"][i, t]), np.asarray(r[0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(d["depth"][i, t]), np.asarray(dp[0]), atol=1e-5)
    # the first observation of every episode is its start pose
    np.testing.assert_allclose(np.asarray(d["pos"][:, 0, :2]), np.asarray(eps.start[ep, :2]), atol=1e-5)


def test_a_few_steps_lower_the_loss_on_the_buffer(run):
    _, _, ncfg, ocfg, _, res = run
    buf, params, opt = res["buffer"], res["params"], res["opt_state"]
    # the buffer's rows are in the teacher-forced loop's own batch layout: its train step takes
    # them (traced only, its shape / dtype checks run; no compile)
    b = {k: (jnp.asarray(buf.data[k], jnp.float32) if k in D.FRAME_KEYS else buf.data[k]) for k in D.TRAIN_KEYS}
    out = jax.eval_shape(loop.train_step, params, opt, b, jax.random.key(0), ncfg, ocfg)
    assert out[2]["loss"].shape == ()
    before = jax.device_get(D.buffer_eval(params, buf, ncfg, 4))
    assert int(before["n_valid"]) == 4 * T
    key = jax.random.key(5)
    losses = [float(before["loss"])]
    for s in range(10):  # 20 steps of 2-episode minibatches (lr 1e-3)
        params, opt, st = D.train_from_buffer(params, opt, buf, jax.random.fold_in(key, s), ncfg, ocfg, 2, 2)
        if s % 5 == 4:
            losses.append(float(jax.device_get(D.buffer_eval(params, buf, ncfg, 4))["loss"]))
    print("buffer loss", losses)
    assert losses[2] < losses[1] < losses[0] and losses[2] < 0.8 * losses[0], losses


# ---------------------------------------------------------------------------------------------
# Checkpoints: a killed run resumes exactly
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stopped(setup, run, tmp_path_factory):
    """DCFG with ckpt_every=0 (a resumable field), stopped by a real SIGTERM during phase 1 of
    2 (sent from inside its training, as timeout / SLURM would): the phase finishes, is
    checkpointed and TrainingStopped is raised. Tests copy the folder before touching it."""
    import signal

    from vln_jax.train.interrupt import TrainingStopped

    out = tmp_path_factory.mktemp("stopped") / "run"
    real, before = D.train_from_buffer, signal.getsignal(signal.SIGTERM)

    def killed(*a, **k):  # noqa: ANN002, ANN003, ANN202
        os.kill(os.getpid(), signal.SIGTERM)  # handled between bytecodes, mid-phase
        return real(*a, **k)

    mp = pytest.MonkeyPatch()
    mp.setattr(D, "train_from_buffer", killed)
    try:
        with pytest.raises(TrainingStopped) as info:
            _train(setup, out, dataclasses.replace(DCFG, ckpt_every=0))
    finally:
        mp.undo()
    assert signal.getsignal(signal.SIGTERM) is before, "the handler is gone again"
    return out, info.value


def test_sigterm_checkpoints_the_phase_and_a_rerun_resumes_exactly(setup, run, stopped, tmp_path):
    """Stopped after phase 1 by SIGTERM, then rerun: the same per-phase records and the same
    params / optimiser state / buffer as the uninterrupted run, bit for bit (the resumed phase
    runs the same programs on the same restored inputs: params, opt state and buffer are
    stored exactly, phase n's key is fold_in(run key, n)); log.jsonl holds each phase once."""
    full = run[5]
    src, stop = stopped
    assert stop.iteration == 1 and stop.exit_code == 143 and stop.checkpoint.endswith("ckpt_00000001")
    assert "stopped by SIGTERM after iteration 1" in str(stop)
    part = tmp_path / "run"
    shutil.copytree(src, part)
    log_path = part / D.LOG_FILE
    assert [json.loads(ln)["phase"] for ln in log_path.read_text().splitlines()] == [1]
    # as if killed after logging phase 2 but before its checkpoint, mid-way through a line
    log_path.write_text(log_path.read_text() + json.dumps({"kind": "dagger", "phase": 2}) + '\n{"kind": "dag')

    lines = []
    res = _train(setup, part, log=lines.append)  # ckpt_every=1 again: a resumable field
    assert res["resumed_from"].endswith("ckpt_00000001") and "resumed from" in lines[0]
    skip = {"seconds"}
    assert [{k: v for k, v in r.items() if k not in skip} for r in res["history"]] == \
        [{k: v for k, v in r.items() if k not in skip} for r in full["history"]]
    for name in ("params", "opt_state", "buffer"):
        for a, b in zip(jax.tree.leaves(full[name]), jax.tree.leaves(res[name]), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    logged = [json.loads(ln) for ln in log_path.read_text().splitlines()]
    assert [r["phase"] for r in logged] == [1, 2], "each phase exactly once"
    assert [r["loss"] for r in logged] == [r["loss"] for r in full["history"]]
    assert sorted(os.listdir(part / "checkpoints")) == ["ckpt_00000001", "ckpt_00000002"]

    # a finished run rerun: nothing to do, the same state back
    again = _train(setup, part)
    assert again["resumed_from"].endswith("ckpt_00000002") and len(again["history"]) == 2
    # another config: refused before any array is read, the differing field named
    with pytest.raises(checkpoint.CheckpointError, match=r"dagger\.beta0: saved 1\.0, current 0\.5"):
        _train(setup, part, dataclasses.replace(DCFG, beta0=0.5))


def test_corrupt_buffer_file_is_named(setup, run, stopped, tmp_path):
    """A truncated or corrupt buffer.npz in the newest checkpoint fails with an error naming it
    (no silent fallback to an older checkpoint or a fresh start); the file itself is a plain
    .npz of the buffer's arrays, its size given by buffer_file_bytes."""
    src, stop = stopped
    buf_file = os.path.join(stop.checkpoint, D.BUFFER_FILE)
    ncfg, full = run[2], run[5]
    body = D.buffer_file_bytes(DCFG.buffer_capacity, T, ncfg)
    assert body < os.path.getsize(buf_file) < body + 1024 * len(D.buffer_layout(full["buffer"]))
    template = jax.eval_shape(lambda b: b, full["buffer"])
    held = D.read_buffer(buf_file, template)
    assert int(held.size) == int(held.seen) == 2
    with np.load(buf_file, allow_pickle=False) as z:
        assert sorted(z.files) == sorted(D.buffer_layout(full["buffer"]))

    size = os.path.getsize(buf_file)
    for damage, msg in ((lambda raw: raw[: size // 2], rf"buffer\.npz: {size // 2} bytes, manifest says {size} "
                         r"\(truncated or corrupt\) in .*ckpt_00000001"),
                        (lambda raw: raw[:100] + bytes([raw[100] ^ 1]) + raw[101:],
                         r"buffer\.npz: sha256 .* \(corrupt\) in .*ckpt_00000001")):
        part = tmp_path / f"run{len(msg)}"
        shutil.copytree(src, part)
        path = part / "checkpoints" / "ckpt_00000001" / D.BUFFER_FILE
        path.write_bytes(damage(path.read_bytes()))
        with pytest.raises(checkpoint.CheckpointError, match=msg):
            _train(setup, part)
        assert [json.loads(ln)["phase"] for ln in (part / D.LOG_FILE).read_text().splitlines()] == [1], \
            "nothing already written is lost"

    # read_buffer itself: not a zip, or arrays of another shape, are named too
    bad = tmp_path / D.BUFFER_FILE
    bad.write_bytes(b"not a zip file")
    with pytest.raises(checkpoint.CheckpointError, match=r"buffer\.npz in .*: not a \.npz \(zip\) file"):
        D.read_buffer(str(bad), template)
    other = jax.eval_shape(lambda b: D.Buffer({**b.data, "pos": b.data["pos"][:, :1]}, b.size, b.seen), full["buffer"])
    with pytest.raises(checkpoint.CheckpointError, match=r"data/pos is float32\[4, 4, 3\], this run's buffer needs "
                                                      r"float32\[4, 1, 3\]"):
        D.read_buffer(buf_file, other)


def test_buffer_file_round_trip_bfloat16(tmp_path):
    buf = D.buffer_init(_rows([0]), 3, frame_dtype="bfloat16")
    buf = D.buffer_add(buf, _rows([7, 8]), jax.random.key(0), "reservoir")
    path = str(tmp_path / D.BUFFER_FILE)
    D.write_buffer(buf, path)
    back = D.read_buffer(path, jax.eval_shape(lambda b: b, buf))
    assert back.data["rgb"].dtype == jnp.bfloat16 and int(back.size) == 2 and int(back.seen) == 2
    for a, b in zip(jax.tree.leaves(buf), jax.tree.leaves(back), strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_prev_action_student_is_fed_the_executed_action_and_training_replays_it(setup):
    """A ``prev_action`` navigator in the mixture rollout (beta 0.5: some decisions the expert's,
    some the student's) is fed the *executed* previous action; the buffer's teacher-forced pass
    (``buffer_eval``: ``executed`` shifted, not the labels) reproduces the student's greedy
    choices at every step, and replaying the labels instead does not."""
    env, eps, ncfg = setup
    cfg = dataclasses.replace(ncfg, prev_action=True)
    params = navigator.init(jax.random.key(4), cfg)
    params["prev_action"] = 3.0 * params["prev_action"] / jnp.std(params["prev_action"])
    r = D.make_mixture_rollout(env, cfg, decisions=T)(params, eps, 0.5, jax.random.key(0))
    rows = D.rollout_rows(r, 0)
    buf = D.buffer_add(D.buffer_init(rows, 2), rows, jax.random.key(0), "ring")
    executed, labels = np.asarray(rows["executed"]), np.asarray(rows["actions"])
    # the previous actions differ where an executed action before the last step was not the label
    assert np.any(executed[:, :-1] != labels[:, :-1]), "the student drove somewhere before the last step"
    logits = D.buffer_eval(params, buf, cfg, 2)["logits"]  # [2, T, 3]
    np.testing.assert_array_equal(np.asarray(jnp.argmax(logits, -1)), np.asarray(rows["student"]))
    as_labels = buf._replace(data={**buf.data, "executed": buf.data["actions"]})
    assert np.abs(np.asarray(D.buffer_eval(params, as_labels, cfg, 2)["logits"]) - np.asarray(logits)).max() > 1e-4


def test_student_forward_at_the_asked_precision_physics_at_the_default(setup):
    """``matmul_precision="tensorfloat32"``: the student's convs / matmuls in the mixture rollout
    (language once, then per step the visual token and the LXRT step; the scan body appears once
    in the jaxpr) trace at TF32 ("HIGH"), and the rest (MJX, renderer, expert, frame resizing)
    keeps the process default ("HIGHEST", tests/conftest.py). (Last in the file: the physics'
    traces of the runs above are reused.)"""
    env, eps, ncfg = setup
    params = jax.eval_shape(lambda k: navigator.init(k, ncfg), jax.random.key(0))
    roll = D.make_mixture_rollout(env, ncfg, decisions=T, matmul_precision="tensorfloat32")
    counts = helpers.dot_precisions(jax.make_jaxpr(roll)(params, eps, 0.5, jax.random.key(1)))

    def student(params, ids, lang_mask, rgb, depth):  # noqa: ANN001, ANN202
        p = navigator.compute_params(params, ncfg)
        lang = navigator.encode_language(p, ids, lang_mask, ncfg)
        vis = navigator.visual_tokens(p, rgb, depth, ncfg)[0]
        return navigator.memory_step(p, navigator.init_carry(lang, ncfg), vis, lang, lang_mask, ncfg)

    vc = ncfg.vision
    rgb = jnp.zeros((1, vc.image_height, vc.image_width, 3))
    depth = jnp.zeros((1, vc.depth_height, vc.depth_width, 1))
    forward = helpers.dot_precisions(jax.make_jaxpr(student)(params, eps.ids[0], eps.lang_mask[0], rgb, depth))
    assert set(forward) == {"HIGHEST"} and forward["HIGHEST"] > 0
    assert counts.get("HIGH") == forward["HIGHEST"] and counts.get("HIGHEST", 0) > 0, (counts, forward)
