"""``python -m experiments.ablation`` (issue 7's experiment table) without running the heavy
runners: the step plan (row dependencies, DAgger from the teacher-forced checkpoint, the bank
only for the MGDM rows, one shared evaluation dataset), the resume / skip / failure semantics of
a step, and the table built from hand-written reports (SR deltas, cost columns, the
long-horizon breakdown, the warning when rows were evaluated on different datasets)."""

import dataclasses
import json
import os

import pytest

from experiments import ablation as A
from vln_jax.eval import ablation_table as T


def steps_of(argv):
    return {s.name: s for s in A.plan(A.parse(argv))}


def flag(step, name):
    return step.argv[step.argv.index(name) + 1]


def test_plan_rows_and_dependencies(tmp_path):
    out = str(tmp_path / "o")
    st = steps_of(["--out", out, "--tasks", "r2r", "--rows", "dagger,short_long,combined"])
    names = list(st)
    # the dagger row needs the baseline's teacher-forced run, which is trained but not evaluated
    assert names[:3] == ["r2r.gen_train", "r2r.gen_eval", "r2r.baseline.train"]
    assert "r2r.baseline.eval" not in st and "r2r.dagger.train" not in st
    d = st["r2r.dagger.dagger"]
    assert flag(d, "--init") == os.path.join(out, "work", "r2r.baseline.tf", "checkpoints", "best")
    assert d.clear == d.keep == flag(d, "--out") and flag(d, "--schedule") == "dagger"
    assert flag(d, "--ckpt-every") == "3"  # a cut DAgger step resumes from its last checkpoint
    assert "--frame-dtype" not in d.argv  # float32 frames: the DaggerConfig default, no flag
    half = steps_of(["--out", out, "--tasks", "r2r", "--rows", "dagger", "--dagger-frame-dtype", "bfloat16"])
    assert flag(half["r2r.dagger.dagger"], "--frame-dtype") == "bfloat16"
    assert flag(st["r2r.dagger.eval"], "--checkpoint") == flag(d, "--out")
    assert flag(st["r2r.short_long.train"], "--memory") == "short_long"
    assert flag(st["r2r.combined.train"], "--memory") == "combined"
    assert flag(st["r2r.combined.dagger"], "--init").startswith(os.path.join(out, "work", "r2r.combined.tf"))
    # the bank (training data) only for the MGDM rows; every row on the same evaluation data
    assert flag(st["r2r.short_long.eval"], "--bank") == flag(st["r2r.baseline.train"], "--data")
    assert "--bank" not in st["r2r.dagger.eval"].argv
    evals = [s for s in st.values() if s.name.endswith(".eval")]
    assert len({flag(s, "--data") for s in evals}) == 1 and {flag(s, "--split") for s in evals} == {"unseen"}
    gen = st["r2r.gen_eval"]
    assert flag(gen, "--seed") == "1" and flag(st["r2r.gen_train"], "--seed") == "0"
    assert "--policy" not in gen.argv  # auto: generate_dataset's default (the shipped policy)


def test_plan_long_horizon_and_overrides(tmp_path):
    st = steps_of(["--out", str(tmp_path), "--tasks", "long_horizon", "--rows", "topological", "--policy",
                   "standing", "--", "task.max_distance=2.5"])
    assert list(st) == ["long_horizon.gen_train", "long_horizon.gen_eval", "long_horizon.topological.train",
                        "long_horizon.topological.eval", "long_horizon.floor.eval"]
    # the reference row: Stop at every decision, on the rows' evaluation set, with their policy
    floor = st["long_horizon.floor.eval"]
    assert flag(floor, "--agent") == "stop" and "--checkpoint" not in floor.argv
    for f in ("--data", "--episodes", "--split", "--policy"):
        assert flag(floor, f) == flag(st["long_horizon.topological.eval"], f), f
    assert flag(floor, "--out") == os.path.join(str(tmp_path), "eval", "long_horizon.floor")
    assert not any(n.endswith(".floor.eval") for n in steps_of(["--out", str(tmp_path), "--tasks", "r2r"]))
    assert st["long_horizon.gen_train"].argv[-1] == "task.max_distance=2.5"
    assert flag(st["long_horizon.gen_train"], "--task") == "long_horizon"
    assert flag(st["long_horizon.topological.eval"], "--split") == "long_horizon"
    assert flag(st["long_horizon.topological.eval"], "--policy") == "standing"


def test_matmul_precision_reaches_the_navigator_steps_only(tmp_path):
    """--matmul-precision goes to every training, DAgger and evaluation step, not to generation;
    without it no step's flags change (finished steps of older runs stay valid)."""
    argv = ["--out", str(tmp_path), "--tasks", "r2r", "--rows", "dagger"]
    plain = steps_of(argv)
    assert not any("--matmul-precision" in s.argv for s in plain.values())
    st = steps_of([*argv, "--matmul-precision", "tensorfloat32"])
    for name in ("r2r.baseline.train", "r2r.dagger.dagger", "r2r.dagger.eval"):
        assert flag(st[name], "--matmul-precision") == "tensorfloat32", name
    assert st["r2r.gen_train"].argv == plain["r2r.gen_train"].argv


@pytest.mark.parametrize("argv, msg", [
    (["--rows", "baseline,memory"], "--rows"),
    (["--tasks", "vln"], "--tasks"),
    (["--iterations", "0"], "--iterations=0"),
    (["--dagger-ckpt-every", "-1"], "--dagger-ckpt-every=-1"),
    (["--prev-action", "stop"], "--prev-action stop: r2r navigators have no Stop"),  # default tasks: r2r too
])
def test_bad_flags_name_the_flag(tmp_path, argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        A.parse(["--out", str(tmp_path), *argv])
    assert msg in str(e.value)


def test_step_runs_once_then_is_skipped_and_failures_leave_no_marker(tmp_path):
    out = str(tmp_path / "o")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "log.jsonl").write_text('{"kind": "train", "samples_per_s": 3.0}\n')
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / "x").write_text("partial")
    ok = A.Step("t.ok", ("platform",), clear=str(stale), keep=str(run_dir))
    logs = []
    done = A.run_step(ok, out, logs.append)
    assert done["rc"] == 0 and not stale.exists()  # cleared before the step ran
    assert os.path.exists(os.path.join(out, "runs", "run", "log.jsonl"))
    assert os.path.getsize(os.path.join(out, "logs", "t.ok.log")) > 0
    again = A.run_step(ok, out, logs.append)
    assert again == done and "skipped" in logs[-1]
    changed = A.Step("t.ok", ("platform", "--terse"))
    with pytest.raises(RuntimeError, match="other flags"):
        A.run_step(changed, out, logs.append)
    bad = A.Step("t.bad", ("vln_jax_no_such_module",), clear=str(stale))
    stale.mkdir()
    (stale / "x").write_text("partial")
    with pytest.raises(RuntimeError, match="t.bad failed"):
        A.run_step(bad, out, logs.append)
    assert not os.path.exists(os.path.join(out, "steps", "t.bad.json"))
    assert not stale.exists(), "no earlier try: its folder is cleared"
    # an unfinished try with the same flags left its folder: kept, so the step resumes (DAgger)
    stale.mkdir()
    (stale / "x").write_text("partial")
    with pytest.raises(RuntimeError, match="t.bad failed"):
        A.run_step(bad, out, logs.append)
    assert (stale / "x").read_text() == "partial"
    # ... but one with other flags is cleared
    with pytest.raises(RuntimeError, match="t.bad failed"):
        A.run_step(A.Step("t.bad", ("vln_jax_no_such_module", "--x"), clear=str(stale)), out, logs.append)
    assert not stale.exists()


def fake_cpu_run(run, step, *, memory=None, iterations=None, drop_opt_state=True):
    """A finished teacher-forced run folder as train_navigator leaves it (tiny params), with the
    step's flags in its config.json, for --adopt."""
    import numpy as np

    from vln_jax.model.navigator import preset
    from vln_jax.train import checkpoint as ck

    ref = preset(flag(step, "--preset"))
    its = int(flag(step, "--iterations")) if iterations is None else iterations
    best = ck.save(os.path.join(run, "checkpoints"), its, {"w": np.ones(3, np.float32)},
                   {"m": np.zeros(3, np.float32)}, {}, tag="best")
    if drop_opt_state:  # what a carry of an evaluation-only copy holds
        os.remove(os.path.join(best, ck.OPT_FILE))
    nav = {"memory": memory or flag(step, "--memory"), "lxrt_layers": ref.lxrt_layers,
           "language": {"hidden_size": ref.language.hidden_size, "num_layers": ref.language.num_layers},
           "vision": {"image_height": ref.vision.image_height}}
    train = {"dataset_hash": "d" * 64, "iterations": its, "batch_size": int(flag(step, "--batch-size")),
             "t_buckets": int(flag(step, "--t-buckets")), "matmul_precision": "tensorfloat32"}
    with open(os.path.join(run, "config.json"), "w") as f:
        json.dump({"navigator": nav, "train": train, "optim": {"lr": 3e-4}}, f)
    with open(os.path.join(run, "log.jsonl"), "w") as f:
        for i in (1, its):
            f.write(json.dumps({"kind": "train", "iter": i, "samples_per_s": 2.5}) + "\n")
    data = flag(step, "--data")
    os.makedirs(data, exist_ok=True)
    with open(os.path.join(data, "manifest.json"), "w") as f:
        json.dump({"dataset_hash": "d" * 64}, f)


def test_adopt_a_run_trained_elsewhere(tmp_path):
    """--adopt: a teacher-forced run made on another machine (its optimizer state left out)
    becomes the step when its flags match, is copied to the step's run folder, and its cost and
    machine reach the marker and the table; a run of other flags or a bad entry is refused with
    what differs."""
    out = str(tmp_path / "o")
    argv = ["--out", out, "--tasks", "r2r", "--rows", "baseline,short_long", "--matmul-precision",
            "tensorfloat32", "--t-buckets", "3"]
    st = steps_of(argv)
    base, sl = st["r2r.baseline.train"], st["r2r.short_long.train"]
    fake_cpu_run(str(tmp_path / "cpu_base"), base)
    fake_cpu_run(str(tmp_path / "cpu_sl"), sl, memory="none")  # the wrong memory
    assert A.adoption_mismatches(base, str(tmp_path / "cpu_base")) == []
    spec = tmp_path / "adopt.json"
    entries = [{"step": "r2r.baseline.train", "run": str(tmp_path / "cpu_base"), "seconds": 4344.0,
                "where": "2-core CPU"},
               {"step": "r2r.short_long.train", "run": str(tmp_path / "cpu_sl"), "seconds": 3744,
                "where": "2-core CPU"}]
    spec.write_text(json.dumps(entries))
    adopted = A.read_adopt(str(spec), list(st.values()))
    # one file serves runs of other --rows: a step this run lacks is left out
    only_base = A.plan(A.parse([*argv[:5], "baseline", *argv[6:]]))
    assert list(A.read_adopt(str(spec), only_base)) == ["r2r.baseline.train"]
    logs = []
    done = A.adopt_step(base, adopted["r2r.baseline.train"], out, logs.append)
    assert done["seconds"] == 4344.0 and done["adopted"]["where"] == "2-core CPU"
    assert done["argv"] == list(base.argv) and "adopted" in logs[-1]
    assert os.path.isfile(os.path.join(base.keep, "checkpoints", "best", "params.safetensors"))
    assert os.path.exists(os.path.join(out, "runs", "r2r.baseline.tf", "log.jsonl"))
    assert A.adopt_step(base, adopted["r2r.baseline.train"], out, logs.append) == done  # done: skipped
    os.remove(os.path.join(out, "steps", "r2r.baseline.train.json"))  # killed after the copy:
    assert A.adopt_step(base, adopted["r2r.baseline.train"], out, logs.append)["seconds"] == 4344.0  # reused
    with pytest.raises(RuntimeError, match=r"navigator.memory: 'none', the step wants 'short_long'"):
        A.adopt_step(sl, adopted["r2r.short_long.train"], out, logs.append)
    assert not os.path.exists(os.path.join(out, "steps", "r2r.short_long.train.json"))
    fake_cpu_run(str(tmp_path / "short"), sl, iterations=100)
    assert any(m.startswith("train.iterations: 100") for m in A.adoption_mismatches(sl, str(tmp_path / "short")))
    # the loss weights must match too: an unweighted run cannot stand in for a weighted step
    weighted = steps_of([*argv, "--class-weights", "1,1,2"])["r2r.baseline.train"]
    assert A.adoption_mismatches(weighted, str(tmp_path / "cpu_base")) == [
        "optim.class_weights: None, the step wants [1.0, 1.0, 2.0]"]
    # and the mirror augmentation (a run without the field counts as unmirrored)
    mirrored = steps_of([*argv, "--mirror", "0.5"])["r2r.baseline.train"]
    assert A.adoption_mismatches(mirrored, str(tmp_path / "cpu_base")) == ["optim.mirror: 0.0, the step wants 0.5"]
    # and the previous-action input (a run without the field counts as without it)
    fed = steps_of([*argv, "--prev-action"])["r2r.baseline.train"]
    assert fed.argv[-2:] == ("--prev-action", "--no-progress") and "--prev-action" not in base.argv
    assert A.adoption_mismatches(fed, str(tmp_path / "cpu_base")) == [
        "navigator.prev_action: False, the step wants True"]
    # fed only whether it was a Stop: its own argv value, compared with the run's feed
    lh_stop = steps_of(["--out", out, "--tasks", "long_horizon", "--prev-action", "stop"])["long_horizon.baseline.train"]
    assert lh_stop.argv[-3:] == ("--prev-action", "stop", "--no-progress")
    # (r2r refuses the Stop feed; the argv of such a step against this run, for the comparison)
    stop_fed = dataclasses.replace(fed, argv=(*fed.argv[:-1], "stop", "--no-progress"))
    assert A.prev_action_feed_of(stop_fed.argv) == "stop" and A.prev_action_feed_of(fed.argv) == "all"
    assert A.prev_action_feed_of(base.argv) == "all" and A.prev_action_argv(None) == ()
    assert A.adoption_mismatches(stop_fed, str(tmp_path / "cpu_base")) == [
        "navigator.prev_action: False, the step wants True",
        "navigator.prev_action_feed: 'all', the step wants 'stop'"]
    os.remove(os.path.join(tmp_path / "short", "checkpoints", "best", "params.safetensors"))
    assert "params.safetensors: missing" in A.adoption_mismatches(sl, str(tmp_path / "short"))[0]
    # the table names the machine the training ran on
    fake_report(out, "r2r", "baseline", {"success": 0.2, "spl": 0.1})
    assert "ran on another machine (`--adopt`) for baseline (2-core CPU)" in "\n".join(
        T.task_tables(T.collect([out]), "r2r"))
    # malformed entries name the entry and field
    for bad_entries, msg in (([{**entries[0], "seconds": "long"}], "entry 0: field 'seconds'"),
                             ([{**entries[0], "step": "r2r.baseline.eval"}], "not a teacher-forced step"),
                             ([{**entries[0], "step": "r2r.basline.train"}], "not a teacher-forced step"),
                             ([entries[0], entries[0]], "listed twice"),
                             ({"step": 1}, "must be a JSON list")):
        spec.write_text(json.dumps(bad_entries))
        with pytest.raises(SystemExit, match=msg):
            A.read_adopt(str(spec), list(st.values()))


def fake_report(root, task, row, overall, lh=False, hash_="h" * 64, by_len=None):
    d = os.path.join(root, "eval", f"{task}.{row}")
    os.makedirs(d, exist_ok=True)
    summary = {"overall": overall, "by_mount": {"head": overall}}
    if lh:
        summary["by_task_length"] = by_len or {"2": overall}
    res = {"agent": f"navigator_{row}", "split": "long_horizon" if lh else "unseen", "episodes": 1000,
           "long_horizon": lh, "dataset_hash": hash_, "summary": summary,
           "timing": {"device": "NVIDIA H100", "episodes_per_s": 12.5, "peak_device_bytes": 3 * 2**30,
                      "carry_bytes": 2048}}
    with open(os.path.join(d, "results.json"), "w") as f:
        json.dump(res, f)
    os.makedirs(os.path.join(root, "steps"), exist_ok=True)
    with open(os.path.join(root, "steps", f"{task}.{row}.eval.json"), "w") as f:
        json.dump({"seconds": 40.0}, f)


def test_table_from_reports(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    r2r = {"oracle_success": 0.5, "ne": 2.0, "spl": 0.3, "progress": 0.4, "fell": 0.0, "episodes": 1000}
    fake_report(a, "r2r", "baseline", dict(r2r, success=0.25))
    fake_report(a, "r2r", "dagger", dict(r2r, success=0.10))  # replaced by folder b's
    fake_report(b, "r2r", "dagger", dict(r2r, success=0.45))
    os.makedirs(os.path.join(a, "runs", "r2r.baseline.tf"))
    with open(os.path.join(a, "runs", "r2r.baseline.tf", "log.jsonl"), "w") as f:
        for sps in (1.0, 2.0, 10.0, 20.0, 30.0):  # the first two (compile) are skipped: median 20
            f.write(json.dumps({"kind": "train", "samples_per_s": sps}) + "\n")
        f.write(json.dumps({"kind": "val", "loss": 1.0}) + "\n")
    with open(os.path.join(a, "steps", "r2r.baseline.train.json"), "w") as f:
        json.dump({"seconds": 120.0}, f)
    lh = {"sr": 0.05, "isr": 0.3, "csr": 0.2, "cgt": 0.25, "tar": 0.4, "ne": 3.0, "tasks": 10}
    fake_report(a, "long_horizon", "topological", lh, lh=True, by_len={"2": dict(lh, tasks=4), "3": dict(lh, tasks=6)})
    doc = T.write_table([a, b], str(tmp_path / "t"))
    assert len(doc["rows"]) == 3
    md = open(str(tmp_path / "t" / "table.md")).read()
    base = next(r for r in doc["rows"] if r["row"] == "baseline")
    assert base["cost"]["train_samples_per_s"] == 20.0 and base["cost"]["train_s"] == 120.0
    assert base["cost"]["eval_peak_gib"] == 3.0 and base["cost"]["carry_kib"] == 2.0
    dag = next(r for r in doc["rows"] if r["row"] == "dagger")
    assert dag["folder"] == b and dag["cost"]["train_s"] is None  # b holds no baseline training marker
    # SR - baseline in points: 0.45 - 0.25 = 20
    assert "| + on-policy imitation (DAgger) | 1000 | 0.450 | 0.500 | 2.000 | 0.300 | 0.400 | 0.000 | 20.000 |" in md
    assert "| baseline (teacher forcing, single state) | 1000 | 0.250 |" in md
    assert "### long_horizon" in md and "| topological | 3 subtasks | 6 | 0.050 |" in md
    assert "| topological | mount=head | 10 |" in md and "Warning" not in md
    assert "reference: stand still" not in md
    # the stand-still reference comes after the variants, with its numbers spelled out below
    fake_report(a, "long_horizon", "floor", dict(lh, sr=0.0, isr=0.112, tar=0.325), lh=True)
    T.write_table([a, b], str(tmp_path / "t3"))
    md = open(str(tmp_path / "t3" / "table.md")).read()
    lh_part = md[md.index("### long_horizon"):]
    assert lh_part.index("| + topological memory |") < lh_part.index("| reference: stand still (Stop at every decision) |")
    assert "ISR 0.112" in lh_part and "TAR 0.325" in lh_part
    # rows evaluated on different datasets are flagged
    fake_report(b, "r2r", "baseline", dict(r2r, success=0.25), hash_="g" * 64)
    fake_report(b, "r2r", "dagger", dict(r2r, success=0.45), hash_="f" * 64)
    T.write_table([b], str(tmp_path / "t2"))
    assert "not comparable" in open(str(tmp_path / "t2" / "table.md")).read()


def test_table_reads_gzipped_reports_and_logs(tmp_path):
    """A committed raw folder may keep results.json / log.jsonl gzipped; the table is the same."""
    import gzip
    import shutil

    a = str(tmp_path / "a")
    lh = {"sr": 0.001, "isr": 0.041, "csr": 0.031, "cgt": 0.028, "tar": 0.277, "ne": 4.856, "tasks": 1000}
    fake_report(a, "long_horizon", "combined", lh, lh=True)
    os.makedirs(os.path.join(a, "runs", "long_horizon.combined.tf"))
    with open(os.path.join(a, "runs", "long_horizon.combined.tf", "log.jsonl"), "w") as f:
        for sps in (0.1, 5.0, 30.0, 32.0, 40.0):
            f.write(json.dumps({"kind": "train", "samples_per_s": sps}) + "\n")
    plain = T.write_table([a], str(tmp_path / "plain"))
    for p in (os.path.join(a, "eval", "long_horizon.combined", "results.json"),
              os.path.join(a, "runs", "long_horizon.combined.tf", "log.jsonl")):
        with open(p, "rb") as src, gzip.open(p + ".gz", "wb") as dst:
            shutil.copyfileobj(src, dst)
        os.remove(p)
    packed = T.write_table([a], str(tmp_path / "packed"))
    assert packed["rows"][0]["cost"]["train_samples_per_s"] == 32.0
    assert packed["rows"][0]["summary"] == plain["rows"][0]["summary"]
    assert open(str(tmp_path / "packed" / "table.md")).read() == open(str(tmp_path / "plain" / "table.md")).read()


def write_confusion(run_dir, conf, with_summary=False):
    os.makedirs(run_dir, exist_ok=True)
    doc = {"actions": ["forward", "left", "right"], "confusion_true_by_pred": conf}
    if with_summary:
        from vln_jax.train.val_report import summarise_confusion

        doc["summary"] = summarise_confusion(conf, doc["actions"])
    with open(os.path.join(run_dir, "confusion.json"), "w") as f:
        json.dump(doc, f)


def test_table_shows_teacher_forced_accuracy_and_flags_collapse(tmp_path):
    a = str(tmp_path / "a")
    r2r = {"success": 0.017, "oracle_success": 0.1, "ne": 6.4, "spl": 0.01, "progress": 0.1, "fell": 0.0}
    fake_report(a, "r2r", "baseline", r2r)
    fake_report(a, "r2r", "dagger", r2r)  # reads the baseline's teacher-forced run
    fake_report(a, "r2r", "topological", dict(r2r, success=0.3))
    write_confusion(os.path.join(a, "runs", "r2r.baseline.tf"), [[475, 0, 0], [260, 0, 0], [265, 0, 0]])
    write_confusion(os.path.join(a, "runs", "r2r.topological.tf"), [[40, 5, 5], [5, 20, 5], [5, 5, 10]], True)
    with open(os.path.join(a, "runs", "r2r.topological.tf", "config.json"), "w") as f:
        json.dump({"optim": {"lr": 3e-4, "class_weights": [1.0, 2.0, 1.5]}, "navigator": {"prev_action": True}}, f)
    doc = T.write_table([a], str(tmp_path / "t"))
    rows = {r["row"]: r for r in doc["rows"]}
    assert rows["baseline"]["teacher_forced"]["collapsed"] and rows["dagger"]["teacher_forced"]["collapsed"]
    topo = rows["topological"]["teacher_forced"]
    assert topo.pop("recall") == pytest.approx({"forward": 0.8, "left": 20 / 30, "right": 0.5})
    assert topo == {"val_accuracy": 0.7, "majority_accuracy": 0.5, "collapsed": False,
                    "dominant_prediction": "forward"}
    assert rows["topological"]["class_weights"] == [1.0, 2.0, 1.5] and rows["baseline"]["class_weights"] is None
    md = open(str(tmp_path / "t" / "table.md")).read()
    assert "| 0.475 (collapsed) | 0.475 | F 1.00 / L 0.00 / R 0.00 |" in md, md
    assert rows["topological"]["prev_action"] and not rows["baseline"]["prev_action"]
    assert "| + topological memory [loss weights 1,2,1.5] [previous action fed] |" in md and "| 0.700 | 0.500 | F 0.80 / L 0.67 / R 0.50 |" in md
    assert "collapsed onto one action** " in md and "of baseline, dagger collapsed" in md
    # a run fed only whether its previous action was a Stop says so
    with open(os.path.join(a, "runs", "r2r.topological.tf", "config.json"), "w") as f:
        json.dump({"navigator": {"prev_action": True, "prev_action_feed": "stop"}}, f)
    T.write_table([a], str(tmp_path / "t3"))
    assert "| + topological memory [previous Stop fed] |" in open(str(tmp_path / "t3" / "table.md")).read()
    # a mirrored run too (session 45)
    with open(os.path.join(a, "runs", "r2r.topological.tf", "config.json"), "w") as f:
        json.dump({"optim": {"lr": 3e-4, "mirror": 0.5, "mirror_token_pairs": [[11, 12]]}}, f)
    doc = T.write_table([a], str(tmp_path / "t4"))
    assert {r["row"]: r["mirror"] for r in doc["rows"]} == {"baseline": 0.0, "dagger": 0.0, "topological": 0.5}
    assert "| + topological memory [mirrored p=0.5] |" in open(str(tmp_path / "t4" / "table.md")).read()


def test_a_collapsed_teacher_forced_step_stops_the_table(tmp_path):
    run_dir = str(tmp_path / "tf")
    step = A.Step("r2r.baseline.train", ("platform",), keep=run_dir)
    A.refuse_collapsed(step)  # no confusion.json yet: nothing to judge
    write_confusion(run_dir, [[40, 5, 5], [5, 20, 5], [5, 5, 10]])
    A.refuse_collapsed(step)
    write_confusion(run_dir, [[475, 0, 0], [260, 0, 0], [265, 0, 0]], with_summary=True)
    with pytest.raises(RuntimeError, match=r"collapsed onto 'forward' \(validation accuracy 0.475, majority"):
        A.refuse_collapsed(step)
    assert A.parse(["--out", str(tmp_path), "--allow-collapsed"]).allow_collapsed


def test_sigterm_reaches_the_running_step(tmp_path):
    """``timeout`` / ``kill`` on the table stops its running step too (which checkpoints on
    SIGTERM), and the table exits 143 with the step unfinished, so a rerun resumes it."""
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    (tmp_path / "slow_step.py").write_text(textwrap.dedent("""
        import signal, sys, time
        def stop(signum, frame):
            open(sys.argv[1], "w").write("got SIGTERM")
            sys.exit(143)
        signal.signal(signal.SIGTERM, stop)
        open(sys.argv[2], "w").write("started")
        time.sleep(60)
    """))
    got, started, out = tmp_path / "got", tmp_path / "started", tmp_path / "o"
    driver = (f"import sys; sys.path.insert(0, {str(tmp_path)!r}); from experiments import ablation as A; "
              f"A.run_step(A.Step('t.slow', ('slow_step', {str(got)!r}, {str(started)!r})), {str(out)!r})")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.getcwd()]))
    p = subprocess.Popen([sys.executable, "-c", driver], env=env, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not started.exists():
        assert time.time() - t0 < 60 and p.poll() is None, "the step never started"
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 143, err
    assert got.read_text() == "got SIGTERM", "the child never saw the signal (an orphan)"
    assert "a rerun resumes it" in err
    assert not (out / "steps" / "t.slow.json").exists()
    assert (out / "steps" / "t.slow.started.json").exists()
