"""The dataset generator end to end on CPU (R2R-style, tiny: 16x16 camera, 3-4 room houses,
2 envs, 4 attempts per chunk) with a standing policy: the robot does not walk, so the tasks
start within the success distance (the first action arrives); walking is tested with the
trained policy in test_generate_walking.py. Determinism, resume after a kill, frames re-rendered
bit-identically, tags from the semantic channel, bad input, and the runner with its exports."""

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

from experiments import generate_dataset as runner
from tests import helpers
from vln_jax.config import ConfigError
from vln_jax.data import generate as G
from vln_jax.data import go2_matterport as g2
from vln_jax.data import rerender, vlnce
from vln_jax.data import shards as S
from vln_jax.data import stats as ST
from vln_jax.locomotion.policy import save_policy
from vln_jax.nav import instructions as I
from vln_jax.nav.splitting import Segment
from vln_jax.nav.tasks import TaskConfig
from vln_jax.world import camera
from vln_jax.world.scene import generate_house

# the tiny dataset shared with the evaluation tests (tests/helpers.py): 6 episodes, 16x16 frames
# stored, 3-4 room houses, tasks within the success distance
CFG = helpers.r2r_dataset_config()
# the same dataset through the runner's flags
FLAGS = ["--episodes", "6", "--batch", "2", "--chunk", "4", "--houses", "2", "--store-images", "--preset", "small",
         "--scene.max_rooms", "4", "--nav.camera.width", "16", "--nav.camera.height", "16",
         "--nav.geodesic.grid_size", "128", "--nav.max_control_steps", "100", "--task.min_distance", "0",
         "--task.max_distance", "0.9", "--no-progress"]
POLICY = G.standing_policy()


def quiet(*_):
    pass


@pytest.fixture(scope="module")
def pool():
    return G.build_pool(CFG)


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = helpers.shared_r2r_dataset(tmp_path_factory)  # generated once per session, read-only here
    return out, S.load_manifest(out)


def _bytes(root):
    return {n: open(os.path.join(root, n), "rb").read() for n in sorted(os.listdir(root))
            if n.startswith("shard_") or n == "manifest.json"}


def test_generates_the_requested_episodes(full):
    out, m = full
    assert m.complete and m.episodes == 6 and len(m.shards) == 2  # 4 + 2 of the second chunk's 4
    doc = json.load(open(os.path.join(out, "manifest.json")))
    assert doc["dataset_hash"] == m.dataset_hash() and doc["expert_success_rate"] == m.successes / m.attempts
    assert json.load(open(os.path.join(out, "config.json"))) == G.config_dict(CFG)
    eps, errors = S.load_dataset(out)
    assert not errors and [e.index for e in eps] == list(range(6))
    # the run log gives, per chunk, why the failed attempts failed
    for row in map(json.loads, open(os.path.join(out, "run_log.jsonl"))):
        assert sum(row["failures"].values()) == row["attempts"] - row["successes"] == len(row["failed_distance_left_m"])
    assert len({int(e.fields["attempt"]) for e in eps}) == 6
    for e in eps:
        t = e.num_actions
        assert bool(e.fields["success"]) and t >= 1 and e.steps["action"][-1] == -1
        assert e.images["rgb"].shape == (t + 1, 16, 16, 3) and e.images["depth"].dtype == np.float32
        # the stored camera pose is camera.camera_pose of the stored trunk pose
        cp, cq = jax.vmap(lambda p, q: camera.camera_pose(p, q, "head"))(e.steps["robot_pos"], e.steps["robot_quat"])
        np.testing.assert_allclose(np.asarray(cp), e.steps["camera_pos"], atol=1e-6)
        np.testing.assert_allclose(np.asarray(cq), e.steps["camera_quat"], atol=1e-6)
        # observation 0 is the start: the sampled task's geodesic distance
        assert e.steps["geodesic"][0] == pytest.approx(float(e.fields["gt_distances"][0]), abs=1e-6)
        assert e.steps["geodesic"][-1] < CFG.nav.success_distance
        # depth statistics recorded at generation are those of the frames
        d = e.images["depth"]
        np.testing.assert_allclose(e.steps["depth_stats"][:, 0], d.min(axis=(1, 2)))
        np.testing.assert_allclose(e.steps["depth_stats"][:, 2], d.mean(axis=(1, 2)), rtol=1e-5)
        assert e.meta["instruction"].endswith(f"in the {e.meta['target_regions'][0].rsplit('_', 1)[0].replace('_', ' ')}.")
        assert e.fields["token_mask"][0].sum() > 5


def test_last_chunk_runs_only_the_attempts_it_needs(full, pool, tmp_path):
    """The second chunk keeps 2 of its 4 attempts: it hands out no attempt after the 2 it needs
    have succeeded, and those 2 episodes equal the ones the whole chunk's run keeps."""
    from vln_jax.model.tokenizer import Tokenizer

    out, m = full
    assert [s.attempts for s in m.shards] == [4, 2] and m.attempts == 6
    gen = G.Generator(CFG, POLICY, pool, tokenizer=Tokenizer.from_vocab(os.path.join(out, S.VOCAB)),
                      live_progress=False)  # the shared dataset's rollout program (a cache hit)
    atts, arr = gen.chunk_inputs(1)
    whole, part = gen.launch(arr), gen.launch(arr, need=2)
    assert int(whole.handed) == 4 and int(part.handed) == 2
    eps_whole, st_whole = gen.finish(atts, whole, 4, 2)
    eps_part, st_part = gen.finish(atts, part, 4, 2)
    assert (st_whole["attempts"], st_part["attempts"]) == (4, 2) and st_part["kept"] == 2
    d_part, _ = S.write_shard(str(tmp_path / "part.npz"), eps_part)
    d_whole, _ = S.write_shard(str(tmp_path / "whole.npz"), eps_whole)
    assert d_part == d_whole == m.shards[1].sha256


def test_deterministic_per_seed(full, pool, tmp_path):
    out, m = full
    G.generate(CFG, str(tmp_path / "again"), POLICY, progress=False, pool=pool, log=quiet)
    assert _bytes(str(tmp_path / "again")) == _bytes(out)  # identical manifest and shard bytes
    other = dataclasses.replace(CFG, seed=1)
    m1 = G.generate(other, str(tmp_path / "seed1"), POLICY, progress=False, log=quiet)
    assert m1.dataset_hash() != m.dataset_hash()


def test_resume_after_kill_gives_the_same_dataset(full, pool, tmp_path):
    out, m = full
    d = str(tmp_path / "killed")
    m1 = G.generate(CFG, d, POLICY, max_shards=1, progress=False, pool=pool, log=quiet)
    assert not m1.complete and len(m1.shards) == 1
    # what a kill can leave behind: a written but uncommitted shard, temp files, and a damaged shard
    open(os.path.join(d, "shard_00001.npz"), "wb").write(b"half a shard")
    open(os.path.join(d, "shard_00001.npz.tmp"), "wb").write(b"x")
    open(os.path.join(d, "manifest.json.tmp"), "wb").write(b"{")
    p0 = os.path.join(d, "shard_00000.npz")
    open(p0, "r+b").truncate(os.path.getsize(p0) - 100)
    logs = []
    m2 = G.generate(CFG, d, POLICY, progress=False, pool=pool, log=logs.append)
    assert m2.complete and m2.dataset_hash() == m.dataset_hash()
    assert _bytes(d) == _bytes(out)
    assert not [n for n in os.listdir(d) if n.endswith(".tmp")]
    assert any("shard_00000.npz" in x and "regenerat" in x for x in logs), logs


def test_frames_rerender_bit_identical(full):
    out, _ = full
    stored, _ = S.load_dataset(out, images=True)
    bare, _ = S.load_dataset(out, images=False)
    assert all(e.images is None for e in bare)
    # batch 16: the re-render program of tests/train/test_native_train.py (one compile for both)
    rerender.attach_images(bare, CFG.scene, CFG.nav.geodesic, CFG.nav.camera, batch=16)
    for a, b in zip(stored, bare):
        for k in ("rgb", "depth", "semantic"):
            assert b.images[k].dtype == a.images[k].dtype, k
            np.testing.assert_array_equal(b.images[k], a.images[k], err_msg=f"episode {a.index} {k}")


def test_tags_come_from_the_semantic_frames(full):
    """The on-device tag counts give the same segment tags as instructions.segment_tags on the
    frames themselves."""
    out, _ = full
    eps, _ = S.load_dataset(out)
    for e in eps:
        house = generate_house(int(e.fields["house_seed"]), CFG.scene, CFG.nav.geodesic)
        names = [r.name for r in house.rooms]
        segs = [Segment(*s) for s in e.meta["segments"][0]]
        want = I.segment_tags(e.images["semantic"][1:], segs, names)
        assert e.meta["tags"][0] == want
        counts = np.stack([np.asarray(G.frame_tag_counts(f)) for f in e.images["semantic"][1:]])
        assert G.segment_tags_from_counts(counts, segs, names) == want


def test_stats_report(full):
    out, m = full
    eps, _ = S.load_dataset(out, images=False)
    js, png = ST.write_report(out, eps, m.to_dict())
    st = json.load(open(js))
    assert os.path.getsize(png) > 1000
    assert st["episodes"] == 6 and st["expert_success_rate"] == m.successes / m.attempts
    frac = sum(v["fraction"] for v in st["action_distribution"].values())
    assert frac == pytest.approx(1.0)
    assert 0 < st["depth"]["min"] <= st["depth"]["mean"] <= st["depth"]["max"] <= CFG.nav.camera.max_depth
    assert st["depth"]["std"] > 0 and st["episode_length"]["mean"] >= 1


def test_bad_input_fails_before_any_work(full, tmp_path, capsys):
    out, _ = full
    with pytest.raises(ConfigError, match=r"dataset.episodes=0"):
        G.DatasetConfig(episodes=0)
    with pytest.raises(ConfigError, match=r"task.task='maze'.*r2r"):
        TaskConfig(task="maze")
    with pytest.raises(ConfigError, match=r"task.min_distance=60"):
        G.generate(dataclasses.replace(CFG, task=TaskConfig(min_distance=60, max_distance=80)),
                   str(tmp_path / "far"), POLICY, progress=False, log=quiet)
    with pytest.raises(ConfigError, match=r"none of the dataset.houses=2 houses"):  # no 3-4 room house spans 18 m
        G.generate(dataclasses.replace(CFG, task=TaskConfig(min_distance=18, max_distance=24)),
                   str(tmp_path / "far"), POLICY, progress=False, log=quiet)
    assert not os.path.exists(tmp_path / "far")
    before = _bytes(out)
    with pytest.raises(S.DatasetError, match=r"holds a different dataset.*seed: 0 != 1"):
        G.generate(dataclasses.replace(CFG, seed=1), out, POLICY, progress=False, log=quiet)
    assert _bytes(out) == before
    os.makedirs(tmp_path / "foreign")
    open(tmp_path / "foreign" / "notes.txt", "w").write("mine")
    with pytest.raises(S.DatasetError, match=r"holds files but no manifest.json"):
        G.generate(CFG, str(tmp_path / "foreign"), POLICY, progress=False, log=quiet)
    # the runner: clear messages, exit code 2, nothing written
    for argv, msg in ((["--episodes", "0"], "dataset.episodes=0"), (["--task", "maze"], "task.task='maze'"),
                      (["--export", "csv"], "--export 'csv'"),
                      (["--task", "long_horizon", "--export", "go2_matterport"], "no stop action")):
        assert runner.main([*FLAGS, *argv, "--out", str(tmp_path / "cli"), "--policy", "standing"]) == 2
        assert msg in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "cli")
    with pytest.raises(SystemExit, match="locomotion policy file not found"):
        runner.main([*FLAGS, "--out", str(tmp_path / "cli"), "--policy", str(tmp_path / "none.npz")])
    assert not os.path.exists(tmp_path / "cli")


def test_runner_with_exports_and_rerun(full, tmp_path, capsys):
    out_full, m = full
    pol = str(tmp_path / "standing.npz")
    save_policy(pol, POLICY, {"action_scale": 0.5})
    d = str(tmp_path / "ds")
    argv = [*FLAGS, "--out", d, "--policy", pol, "--export", "go2_matterport", "--export", "vlnce"]
    assert runner.main(argv) == 0
    doc = json.load(open(os.path.join(d, "manifest.json")))
    assert doc["config"]["policy_sha256"] == S.sha256_file(pol)
    # the same episodes as the API run (the config differs only in the policy's identity)
    for a, b in zip(S.load_dataset(out_full)[0], S.load_dataset(d)[0]):
        assert a.meta == b.meta
        np.testing.assert_array_equal(a.steps["camera_pos"], b.steps["camera_pos"])
    for f in ("config.json", "vocab.txt", "stats.json", "stats.png"):
        assert os.path.getsize(os.path.join(d, f)) > 0, f
    eps, errors = g2.read_dataset(os.path.join(d, "go2_matterport"))
    assert not errors and len(eps) == 6
    native = S.load_dataset(d)[0]
    for e, n in zip(eps, native):
        assert e.instruction == n.instruction and len(e.actions) == n.num_actions
        np.testing.assert_array_equal(e.rgbs, n.images["rgb"][1:])
        np.testing.assert_array_equal(e.depths, n.images["depth"][1:])
    vl = vlnce.read(os.path.join(d, "vlnce", "episodes.json.gz"))
    assert len(vl) == 6 and vl[0]["instruction"]["instruction_text"] == native[0].instruction
    assert len(vl[0]["gt_locations"]) == native[0].num_actions + 1 and len(vl[0]["start_rotation"]) == 4
    assert np.linalg.norm(np.subtract(vl[0]["reference_path"][0][:2], vl[0]["start_position"][:2])) < 0.2
    # a rerun of a complete dataset does nothing and keeps it
    before = _bytes(d)
    capsys.readouterr()
    assert runner.main(argv) == 0
    assert "nothing to do" in capsys.readouterr().out and _bytes(d) == before
    shutil.rmtree(d)


def test_policy_auto_resumes_a_set_with_the_policy_it_recorded(tmp_path):
    """``--policy auto``: a new --out gets the shipped policy; resuming the committed R2R training
    set (generated with the previous policy, kept under data/policies/, and before
    ``task.goal_gap`` existed) picks that policy by its sha256, so the resume check passes
    instead of refusing the set as a different dataset."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import tarfile

    with tarfile.open(os.path.join(root, "data", "repro", "r869", "train_869.tgz")) as t:
        t.extractall(tmp_path, filter="data")
    out = str(tmp_path / "train_869")
    recorded = S.load_manifest(out).config["policy_sha256"]
    cwd = os.getcwd()
    os.chdir(root)  # the policy paths are relative to the repository root, as the runners use them
    try:
        assert runner.resolve_policy("auto", str(tmp_path / "new")) == runner.DEFAULT_POLICY
        picked = runner.resolve_policy("auto", out)
        assert picked != runner.DEFAULT_POLICY and S.sha256_file(picked) == recorded
        assert runner.resolve_policy("standing", out) == "standing"
        assert runner.main(["--episodes", "869", "--out", out, "--task", "r2r", "--seed", "0",
                            "--houses", "64", "--batch", "1024", "--preset", "paper", "--no-progress"]) == 0
    finally:
        os.chdir(cwd)


def test_saved_configs_without_goal_gap_read_as_the_legacy_draw(tmp_path):
    """A set committed before ``task.goal_gap`` existed was drawn without it: its config reads
    back with goal_gap 0, an R2R one (which the gap does not touch) compares equal to today's
    default, and a long-horizon one is refused as a different dataset, naming the key."""
    lh = G.DatasetConfig(episodes=4, houses=1, task=TaskConfig(task="long_horizon"))
    lh = dataclasses.replace(lh, nav=dataclasses.replace(lh.nav, long_horizon=True))
    r2r = G.DatasetConfig(episodes=4, houses=1)
    for cfg in (lh, r2r):
        saved = G.config_dict(cfg)
        del saved["task"]["goal_gap"]  # as written before the field existed
        assert G.config_from_dict(saved).task.goal_gap == 0.0
        assert "goal_gap" not in saved["task"], "reading does not change the saved dict"
        out = tmp_path / cfg.task.task
        out.mkdir()
        S.save_manifest(str(out), S.Manifest(saved, S.config_hash(saved), "", [], False))
        if cfg.task.task == "r2r":
            assert G.check_out_dir(str(out), cfg) is not None
        else:
            with pytest.raises(S.DatasetError, match="config differs: task.goal_gap"):
                G.check_out_dir(str(out), cfg)
            legacy = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, goal_gap=0.0))
            assert G.check_out_dir(str(out), legacy) is not None
    # goal_gap None stands for task.min_distance: a legacy set drawn at min_distance 0 (no gap
    # either way) resumes under today's default
    near = dataclasses.replace(lh, task=dataclasses.replace(lh.task, min_distance=0.0))
    saved = G.config_dict(near)
    del saved["task"]["goal_gap"]
    (tmp_path / "near").mkdir()
    S.save_manifest(str(tmp_path / "near"), S.Manifest(saved, S.config_hash(saved), "", [], False))
    assert near.task.goal_gap is None and G.check_out_dir(str(tmp_path / "near"), near) is not None
