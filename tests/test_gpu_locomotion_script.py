"""``tools/gpu_locomotion_stage2.sh`` (issue 3's run on the GPU machine) with ``PIPELINE=1``, on
this CPU with a stand-in ``python`` on PATH (it records its arguments and writes what the three
steps would): the training, the snapshot pick and the quality rows run as one
``tools/gpu_pipeline.sh`` pipeline, each call copies what exists to OUT, the knobs name the chain,
and a later call reports the finished run instead of training again. A mistake here costs a GPU
call, so it is checked before one."""

import os
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tools", "gpu_locomotion_stage2.sh")

# the stand-in: train_locomotion writes a run folder with two snapshots, turn_probe names the
# second as best, the benchmark writes a quality JSON; every call appends its argv to $STUB_LOG
STUB = r"""#!/usr/bin/env bash
echo "$*" >> "$STUB_LOG"
arg() { local want=$1; shift; while [ $# -gt 0 ]; do [ "$1" = "$want" ] && { echo "$2"; return; }; shift; done; }
case "$2" in
  experiments.train_locomotion)
    run=$(arg --out "$@"); mkdir -p "$run/snapshots"
    echo '{"steps": 10}' > "$run/log.jsonl"; echo '{}' > "$run/policy.config.json"
    echo state > "$run/train_state.npz"; echo a > "$run/snapshots/policy_1.npz"; echo b > "$run/snapshots/policy_2.npz"
    echo "policy: $run/policy.npz"; echo "last eval: reward 1.0" ;;
  bench.turn_probe)
    echo '{}' > "$(arg --json "$@")"; echo "best: ${@: -7:1}"; echo "worst tracking 5%" ;;
  experiments.benchmark)
    echo '{}' > "$(arg --out "$@")/locomotion_quality_stub.json"; echo "== locomotion quality"; echo "row ok" ;;
  *) echo "stub python: unexpected $*" >&2; exit 9 ;;
esac
"""


def run_script(tmp_path, **env: str) -> subprocess.CompletedProcess:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "python").write_text(STUB)
    (bin_dir / "python").chmod(0o755)
    e = dict(os.environ, PIPELINE="1", WORK=str(tmp_path / "work"), RUN=str(tmp_path / "run"),
             WAIT_S="60", POLL_S="1", SITE=str(tmp_path / "no_site"), CACHE=str(tmp_path / "no_cache"),
             STUB_LOG=str(tmp_path / "stub.log"), PATH=str(bin_dir) + os.pathsep + os.environ["PATH"], **env)
    return subprocess.run(["bash", SCRIPT, str(tmp_path / "OUT")], cwd=ROOT, env=e, capture_output=True,
                          text=True, timeout=120)


def test_pipeline_mode_trains_picks_and_measures_on_between_calls(tmp_path):
    p = run_script(tmp_path, STATE="none", STEPS="1000", EVALS="2", TRAIN_S="50")
    assert "gpu_pipeline: pipeline started" in p.stdout and "gpu_pipeline: finished rc=0" in p.stdout, p.stdout
    assert p.returncode == 0 and "locomotion pipeline rc=0" in p.stdout, p.stdout + p.stderr
    out = tmp_path / "OUT"
    for name in ("train.log", "log.jsonl", "train_state.npz", "probe.log", "probe.json", "best_policy.npz",
                 "quality.log", "locomotion_quality_stub.json", "stage2.log"):
        assert (out / name).exists(), (name, sorted(os.listdir(out)))
    assert (out / "best_policy.npz").read_text() == "b\n"  # the snapshot the probe named
    calls = (tmp_path / "stub.log").read_text().splitlines()
    train = [c for c in calls if "experiments.train_locomotion" in c]
    assert len(train) == 1 and "--resume-from" not in train[0], calls  # STATE=none: from scratch
    for flag in ("--ppo.num_timesteps 1000", "--ppo.num_evals 2", "--ppo.policy_symmetry sagittal"):
        assert flag in train[0], (flag, train[0])
    chain = (tmp_path / "work" / "pipeline" / "chain").read_text()
    assert "STATE=none" in chain and "STEPS=1000" in chain and "PIPELINE= bash" in chain, chain
    # a second call finds the finished chain: nothing is trained again, the results are copied
    p = run_script(tmp_path, STATE="none", STEPS="1000", EVALS="2", TRAIN_S="50")
    assert "finished in an earlier call (rc=0)" in p.stdout and p.returncode == 0, p.stdout
    assert len([c for c in (tmp_path / "stub.log").read_text().splitlines() if "train_locomotion" in c]) == 1
    # other knobs name another run, which starts anew once the first one has finished, and its
    # training starts without the earlier run's snapshots (the pick chooses among its own)
    (tmp_path / "run" / "snapshots" / "policy_0_stale.npz").write_text("stale\n")
    p = run_script(tmp_path, STATE="none", STEPS="2000", EVALS="2", TRAIN_S="50", PHASE="train")
    assert "another chain finished here" in p.stdout and "finished rc=0" in p.stdout, p.stdout
    train = [c for c in (tmp_path / "stub.log").read_text().splitlines() if "train_locomotion" in c]
    assert len(train) == 2 and "--ppo.num_timesteps 2000" in train[1]
    work_out = tmp_path / "work" / "out"  # the new run starts from an empty folder
    assert (work_out / "train.log").exists() and not (work_out / "best_policy.npz").exists()
    assert sorted(os.listdir(tmp_path / "run" / "snapshots")) == ["policy_1.npz", "policy_2.npz"]
