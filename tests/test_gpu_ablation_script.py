"""``tools/gpu_ablation.sh`` (issue 7's table on the GPU machine) in its dry-run mode, on this
CPU: the committed datasets (``data/repro/*/<set>.tgz``) unpack into WORK under the ablation's
names and are complete, ``RESUME`` puts an earlier call's RUN folder and DAgger runs back, and
the tarball comes out. A mistake here costs a GPU call, so it is checked before one."""

import json
import os
import subprocess
import sys
import tarfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tools", "gpu_ablation.sh")


def run_script(tmp_path, rows: str, **env: str) -> subprocess.CompletedProcess:
    e = dict(os.environ, DRY="1", ADOPT="", WORK=str(tmp_path / "work"), RUN=str(tmp_path / "run"),
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"], **env)
    return subprocess.run(["bash", SCRIPT, str(tmp_path / "OUT"), rows, "120"], cwd=ROOT, env=e,
                          capture_output=True, text=True, timeout=300)


def manifest(path: str) -> dict:
    with open(os.path.join(path, "manifest.json")) as f:
        return json.load(f)


def fake_lh_sets(root) -> str:
    """A folder laid out as ``LH_SETS`` (``<set>.tgz`` holding ``<set>/manifest.json``): the
    unpacking is checked here, not the sets (the committed ones are real datasets)."""
    root.mkdir()
    for name, episodes in (("train_869", 869), ("eval_1000", 1000)):
        d = root / "src" / name
        d.mkdir(parents=True)
        (d / "manifest.json").write_text(json.dumps({"complete": True, "episodes": episodes}))
        with tarfile.open(root / f"{name}.tgz", "w:gz") as t:
            t.add(d, arcname=name)
    return str(root)


def test_committed_sets_unpack_complete(tmp_path):
    p = run_script(tmp_path, "baseline", TASKS="r2r,long_horizon", LH_SETS=fake_lh_sets(tmp_path / "lh_sets"))
    assert p.returncode == 0, p.stderr
    assert "ablation rc=0" in p.stdout, p.stdout
    work = tmp_path / "work"
    for name, episodes in [("r2r_train", 869), ("r2r_eval", 1000),
                           ("long_horizon_train", 869), ("long_horizon_eval", 1000)]:
        m = manifest(str(work / name))
        assert m["complete"] and m["episodes"] == episodes, (name, m["episodes"])
    assert not (work / ".unpack").exists()
    # the dry run prints every step; the gen steps point at the unpacked sets (found complete there)
    for step in ["r2r.gen_train", "r2r.baseline.eval", "long_horizon.gen_eval", "long_horizon.baseline.train"]:
        assert step in p.stdout, step
    assert f"--out {work / 'long_horizon_eval'}" in p.stdout
    # both long-horizon sets are committed: no lh_data.tgz; the ablation folder comes back
    assert not (tmp_path / "OUT" / "lh_data.tgz").exists()
    with tarfile.open(tmp_path / "OUT" / "abl.tgz") as t:
        assert "run/ablation.log" in t.getnames(), t.getnames()


def test_long_horizon_sets_not_committed_are_generated(tmp_path):
    """An LH_SETS folder without the tarballs (the goal-gap sets before their first GPU call):
    nothing is unpacked and the gen steps write the sets into WORK, to come back as lh_data.tgz."""
    (tmp_path / "none").mkdir()
    p = run_script(tmp_path, "baseline", TASKS="long_horizon", LH_SETS=str(tmp_path / "none"))
    assert p.returncode == 0 and "ablation rc=0" in p.stdout, p.stdout + p.stderr
    assert not (tmp_path / "work" / "long_horizon_train").exists()
    assert f"--out {tmp_path / 'work' / 'long_horizon_train'}" in p.stdout


def test_resume_puts_back_markers_and_dagger_runs(tmp_path):
    res = tmp_path / "resume"
    (res / "run" / "steps").mkdir(parents=True)  # the tarball's RUN folder, under RUN's name
    (res / "run" / "steps" / "r2r.combined.dagger.json").write_text('{"name": "r2r.combined.dagger"}')
    best = res / "r2r.combined.dagger" / "checkpoints" / "best"
    best.mkdir(parents=True)
    (best / "params.safetensors").write_bytes(b"x")
    p = run_script(tmp_path, "combined", RESUME=str(res))
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "run" / "steps" / "r2r.combined.dagger.json").exists()
    assert (tmp_path / "work" / "r2r.combined.dagger" / "checkpoints" / "best" / "params.safetensors").exists()
    # the DAgger run travels back in the tarball's dagger_copy/ (logs only: no numbered checkpoint)
    with tarfile.open(tmp_path / "OUT" / "abl.tgz") as t:
        assert any(n.startswith("dagger_copy/r2r.combined.dagger") for n in t.getnames())
    # a RESUME folder that is not an unpacked tarball is refused before anything runs
    bad = run_script(tmp_path / "b", "combined", RESUME=str(tmp_path / "nothing"))
    assert bad.returncode == 2 and f"no {tmp_path / 'nothing' / 'run' / 'steps'}" in bad.stdout, bad.stdout


def test_unset_adopt_without_abl_rows_trains_here(tmp_path):
    """A fresh checkout has no abl_rows/ (ignored by git): ADOPT unset then adopts nothing, says
    so, and the LH DAgger row trains its teacher-forced start first (its baseline is not evaluated
    again). Run from a folder of links to the repo's entries other than abl_rows."""
    tree = tmp_path / "tree"
    tree.mkdir()
    for name in os.listdir(ROOT):
        if name != "abl_rows":
            os.symlink(os.path.join(ROOT, name), tree / name)
    e = dict(os.environ, DRY="1", TASKS="long_horizon", WORK=str(tmp_path / "work"), RUN=str(tmp_path / "lh"),
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    e.pop("ADOPT", None)
    p = subprocess.run(["bash", os.path.join(tree, "tools", "gpu_ablation.sh"), str(tmp_path / "OUT"), "dagger",
                        "120"], cwd=tree, env=e, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "ablation rc=0" in p.stdout, p.stdout + p.stderr
    assert "no abl_rows/adopt.json here: nothing adopted" in p.stdout, p.stdout
    steps = [line.split()[0] for line in p.stdout.splitlines()
             if line.startswith("long_horizon.") and not line.startswith("long_horizon.floor.")]
    assert steps[-3:] == ["long_horizon.baseline.train", "long_horizon.dagger.dagger", "long_horizon.dagger.eval"], steps
    assert "long_horizon.baseline.eval" not in steps


def test_pipeline_mode_runs_the_ablation_on_between_calls(tmp_path):
    """PIPELINE=1: the ablation runs as a tools/gpu_pipeline.sh pipeline (from a snapshot of the
    tree), the call packs as in the plain mode, and a later call reports its status instead of
    running it again."""
    env = {"PIPELINE": "1", "POLL_S": "1", "SITE": str(tmp_path / "no_site"), "CACHE": str(tmp_path / "no_cache")}
    p = run_script(tmp_path, "baseline", **env)
    assert "gpu_pipeline: pipeline started" in p.stdout and "gpu_pipeline: finished rc=0" in p.stdout, p.stdout
    assert p.returncode == 0 and "ablation pipeline rc=0" in p.stdout, p.stdout + p.stderr
    assert "r2r.baseline.eval" in (tmp_path / "run" / "ablation.log").read_text()
    assert (tmp_path / "work" / "pipeline" / "src" / "tools" / "gpu_ablation.sh").exists()
    with tarfile.open(tmp_path / "OUT" / "abl.tgz") as t:
        assert "run/ablation.log" in t.getnames(), t.getnames()
    p = run_script(tmp_path, "baseline", **env)
    assert "finished in an earlier call (rc=0)" in p.stdout and "ablation pipeline rc=0" in p.stdout, p.stdout


def test_rows_at_once_each_in_its_own_pipeline_and_folders(tmp_path):
    """tools/gpu_ablation_rows.sh: every row runs as its own PIPELINE=1 ablation with its own RUN
    / WORK (BASE/<row>/), the memory fraction split between them, and one tarball per row under
    OUT/<row>/ holding only that row's steps; bad ROWS are refused before anything starts."""
    script = os.path.join(ROOT, "tools", "gpu_ablation_rows.sh")
    e = dict(os.environ, DRY="1", ADOPT="", TASKS="long_horizon", BASE=str(tmp_path / "rows"), POLL_S="1",
             SITE=str(tmp_path / "no_site"), CACHE=str(tmp_path / "no_cache"), LH_SETS=fake_lh_sets(tmp_path / "lh_sets"),
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    e.pop("MEM_FRACTION", None)
    (tmp_path / "resume" / "topological" / "lh" / "steps").mkdir(parents=True)  # an earlier call's tarball
    (tmp_path / "resume" / "topological" / "lh" / "steps" / "earlier.json").write_text("{}")
    e["RESUME"] = str(tmp_path / "resume")  # per row: RESUME/<row>; dagger has none
    p = subprocess.run(["bash", script, str(tmp_path / "OUT"), "topological,dagger", "120"], cwd=tmp_path, env=e,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "2 rows at once (topological dagger), XLA_PYTHON_CLIENT_MEM_FRACTION=0.450 each" in p.stdout, p.stdout
    assert sorted(os.listdir(tmp_path / "OUT")) == ["dagger", "topological"]
    for row, want, not_want in [("topological", "long_horizon.topological.eval", "long_horizon.dagger.dagger"),
                                ("dagger", "long_horizon.dagger.dagger", "long_horizon.topological.train")]:
        assert os.listdir(tmp_path / "OUT" / row) == ["abl.tgz"]  # one file per row comes back
        log = (tmp_path / "rows" / row / "lh" / "ablation.log").read_text()
        assert want in log and not_want not in log, log
        assert f"--out {tmp_path / 'rows' / row / 'work' / 'long_horizon_train'}" in log, log
        assert manifest(str(tmp_path / "rows" / row / "work" / "long_horizon_eval"))["episodes"] == 1000
        with tarfile.open(tmp_path / "OUT" / row / "abl.tgz") as t:
            assert "lh/ablation.log" in t.getnames(), t.getnames()
        assert "ablation pipeline rc=0" in (tmp_path / "rows" / row / "call.log").read_text()
        assert (tmp_path / "rows" / row / "lh" / "steps" / "earlier.json").exists() == (row == "topological")
    for rows, msg in [("topological,memory", "row 'memory' is not one of"), ("dagger,dagger", "given twice"),
                      ("baseline,dagger,short_long,topological", "give 1 to MAX_ROWS=3 rows")]:
        bad = subprocess.run(["bash", script, str(tmp_path / "OUT2"), rows], env=e, capture_output=True, text=True)
        assert bad.returncode == 2 and msg in bad.stdout, bad.stdout
        assert not (tmp_path / "OUT2").exists()


def test_lh_sets_script_runs_the_ablations_gen_steps(tmp_path):
    """tools/gpu_lh_sets.sh generates the two long-horizon sets with the ablation's own gen-step
    argv (only --out differs), so rows that get them through SETS find them complete."""
    py = os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]
    p = subprocess.run(["bash", os.path.join(ROOT, "tools", "gpu_lh_sets.sh"), str(tmp_path / "sets"), str(tmp_path / "OUT")],
                       cwd=ROOT, env=dict(os.environ, DRY="1", PATH=py), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    mine = [line.replace(str(tmp_path / "sets"), "DIR") for line in p.stdout.splitlines()]
    e = dict(os.environ, DRY="1", ADOPT="", TASKS="long_horizon", WORK=str(tmp_path / "work"), RUN=str(tmp_path / "run"),
             LH_SETS=str(tmp_path / "none"), PATH=py)
    abl = subprocess.run(["bash", SCRIPT, str(tmp_path / "OUT2"), "baseline", "120"], cwd=ROOT, env=e,
                         capture_output=True, text=True, timeout=300)
    gen = [line.split(" ", 1)[1].replace(str(tmp_path / "work"), "DIR") for line in abl.stdout.splitlines()
           if line.startswith("long_horizon.gen_")]
    assert len(gen) == 2 and sorted(mine) == sorted(gen), (mine, gen)


def test_rows_share_the_sets_given_as_sets(tmp_path):
    """SETS=DIR links DIR's sets into every row's WORK (its gen steps find them there), and a
    linked set does not come back in the row's lh_data.tgz."""
    sets = tmp_path / "sets"
    for name, episodes in (("long_horizon_train", 869), ("long_horizon_eval", 1000)):
        (sets / name).mkdir(parents=True)
        (sets / name / "manifest.json").write_text(json.dumps({"complete": True, "episodes": episodes}))
    e = dict(os.environ, DRY="1", ADOPT="", TASKS="long_horizon", BASE=str(tmp_path / "rows"), POLL_S="1",
             SITE=str(tmp_path / "no_site"), CACHE=str(tmp_path / "no_cache"), LH_SETS=str(tmp_path / "none"),
             SETS=str(sets), PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    p = subprocess.run(["bash", os.path.join(ROOT, "tools", "gpu_ablation_rows.sh"), str(tmp_path / "OUT"),
                        "baseline,combined", "120"], cwd=tmp_path, env=e, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    for row in ("baseline", "combined"):
        work = tmp_path / "rows" / row / "work"
        assert os.path.realpath(work / "long_horizon_train") == str(sets / "long_horizon_train")
        assert manifest(str(work / "long_horizon_eval"))["episodes"] == 1000
        assert os.listdir(tmp_path / "OUT" / row) == ["abl.tgz"], "linked sets are not packed again"
