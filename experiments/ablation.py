"""Issue 7's experiment table: teacher forcing vs on-policy imitation vs memory, on one unseen split.

    python -m experiments.ablation --out DIR [--tasks r2r,long_horizon]
        [--rows baseline,dagger,short_long,topological,combined] [--train-episodes 869]
        [--eval-episodes 1000] [--preset small|paper] [--world paper|small] [--iterations 300]
        [--batch-size 16] [--t-buckets 1] [--lr LR] [--class-weights W,W,W[,W]] [--mirror P] [--prev-action [all|stop]] [--dagger-schedule dagger|alternating|two_stage] [--dagger-iterations 10] [--dagger-rollout-batch 64]
        [--dagger-train-steps 8] [--dagger-buffer 256] [--dagger-ckpt-every 3]
        [--dagger-frame-dtype float32|bfloat16] [--gen-batch 1024] [--eval-batch 256] [--train-houses 64]
        [--eval-houses 16] [--bank-episodes 256] [--policy auto|standing|PATH]
        [--matmul-precision highest|tensorfloat32|default] [--allow-collapsed] [--dry-run]
        [-- generate_dataset config overrides, e.g. task.max_distance=2.5]

For every task (R2R-style episodes scored on unseen houses; long-horizon tasks) it generates a
training set (``--seed 0``, ``--train-houses`` houses) and an evaluation set in other houses
(``--seed 1``: house seeds never overlap), then for every row trains and evaluates a navigator
closed loop on the same evaluation episodes:

- ``baseline``: teacher forcing, single recurrent state (``experiments.train_navigator``);
- ``dagger``: the baseline checkpoint, then on-policy imitation (``experiments.train_dagger
  --init``; ``--dagger-schedule dagger``: beta-mixture rollouts labelled by the expert, aggregated,
  retrained; ``alternating`` / ``two_stage``: LH-VLN's schedules);
- ``short_long``: teacher forcing with MGDM's short-term memory, evaluated with its long-term bank
  (``evaluate --bank``: the training set's frames);
- ``topological``: teacher forcing with the topological-graph memory;
- ``combined``: both memories, then DAgger, evaluated with the bank.

Long-horizon tasks also get the reference row ``floor`` (``evaluate --agent stop``: Stop at every
decision, so each subtask is judged where the robot stood; the table's stand-still floor): ISR,
CSR, CGT or TAR at or below it is not navigation (NOTES.md, session 45).

Every step is one runner process (``python -m experiments.<runner>``) with its log in
``DIR/logs/<step>.log``; a finished step leaves ``DIR/steps/<step>.json`` (rc, seconds) and is
skipped when the command is run again, so a killed run resumes at the step it was in
(generation, teacher-forced training and DAgger resume inside the step; a DAgger step first
tried with other flags starts again from nothing).
A teacher-forced run whose validation predictions collapsed onto one action (>= 98% of steps,
e.g. the small preset at lr 1e-5 predicting ``forward`` only) stops the table with an error naming
its accuracy and the majority-class floor, unless ``--allow-collapsed``.
A ``dagger`` row needs the ``baseline`` row's checkpoint (it is trained first even when only
``dagger`` is asked for). Writes ``DIR/table.md`` and ``DIR/table.json`` (``--table-only``
rebuilds them from the reports already there; several DIRs from separate runs merge with
``--merge DIR ...``) and ``DIR/config.json``; every training run's log.jsonl, plots and config are copied to
``DIR/runs/``. Datasets and checkpoints go under ``--work`` (default ``DIR/work``).

``--adopt FILE.json`` uses teacher-forced runs trained elsewhere (e.g. on a CPU machine, so a
GPU session spends its time on DAgger and evaluation only) as their ``.train`` steps:
``[{"step": "r2r.baseline.train", "run": DIR, "seconds": S, "where": "2-core CPU"}, ...]``.
When the step comes up, DIR must be a finished ``train_navigator`` run with the step's flags
(its ``config.json``: the --data dataset's hash, preset, memory, iterations, batch size, length
buckets, lr, matmul precision; its ``log.jsonl`` reaching the last iteration) and a verified
``checkpoints/best``, whose optimizer state may have been left out (evaluation and DAgger
``--init`` read params only); it is copied to the step's run folder and the step's marker records
S and ``where``, which the table shows as that row's training cost.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

from vln_jax.precision import MATMUL_PRECISIONS  # names only: jax is not imported

ROWS = ("baseline", "dagger", "short_long", "topological", "combined")
FLOOR_ROW = "floor"  # long-horizon reference: ``evaluate --agent stop`` on the evaluation set
TASKS = ("r2r", "long_horizon")
EVAL_SPLIT = {"r2r": "unseen", "long_horizon": "long_horizon"}
KEPT_FILES = ("log.jsonl", "loss.png", "actions.png", "confusion.json", "config.json")


@dataclass(frozen=True)
class Row:
    memory: str  # NavigatorConfig.memory of the teacher-forced stage
    dagger: bool  # on-policy stage after it (two_stage: --init the teacher-forced checkpoint)
    bank: bool  # long-term bank at evaluation
    tf_of: str  # the row whose teacher-forced run this row starts from ("" = its own)


ROW_SPECS = {
    "baseline": Row("none", False, False, ""),
    "dagger": Row("none", True, False, "baseline"),
    "short_long": Row("short_long", False, True, ""),
    "topological": Row("topological", False, False, ""),
    "combined": Row("combined", True, True, ""),
}


@dataclass(frozen=True)
class Step:
    name: str  # unique; DIR/steps/<name>.json when done
    argv: tuple[str, ...]  # the runner's command line after ``python -m``
    clear: str = ""  # a folder removed before the step starts, unless an unfinished try with these flags left it
    keep: str = ""  # a run folder whose logs / plots / config are copied to OUT/runs/<its name>


def _csv(s: str, allowed: tuple[str, ...], flag: str) -> tuple[str, ...]:
    items = tuple(x for x in s.split(",") if x)
    bad = [x for x in items if x not in allowed]
    if bad or not items:
        raise SystemExit(f"error: {flag} {s!r}: accepted values are {list(allowed)} (comma-separated)")
    return items


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    ap.add_argument("--out", required=True, help="report folder (table, logs, step markers)")
    ap.add_argument("--work", default="", help="datasets and checkpoints (default OUT/work)")
    ap.add_argument("--tasks", default="r2r,long_horizon")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--train-episodes", type=int, default=869)
    ap.add_argument("--eval-episodes", type=int, default=1000)
    ap.add_argument("--preset", default="small", choices=("small", "paper"), help="navigator preset")
    ap.add_argument("--world", default="paper", choices=("small", "paper"), help="world preset (camera)")
    ap.add_argument("--iterations", type=int, default=300, help="teacher-forced iterations")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--t-buckets", type=int, default=1,
                    help="teacher-forced training: length buckets (train_navigator --t-buckets)")
    ap.add_argument("--class-weights", default=None,
                    help="per-action loss weights of every teacher-forced and DAgger step, one per action "
                         "(forward,left,right[,stop]), e.g. 1,1,1,10 for long-horizon (default: unweighted)")
    ap.add_argument("--mirror", type=float, default=None,
                    help="probability that a training episode is fed left/right mirrored, in every teacher-forced "
                         "and DAgger step (train_navigator --mirror; default: off)")
    ap.add_argument("--prev-action", nargs="?", const="all", default=None, choices=("all", "stop"),
                    help="every row's navigator is fed its previous action (train_navigator --prev-action; "
                         "'--prev-action stop': only whether it was a Stop, long_horizon only; DAgger and "
                         "evaluation take it from the checkpoint; overrides after it must follow '--')")
    ap.add_argument("--lr", type=float, default=None, help="AdamW lr of every training step (default: the preset's, "
                    "vln_jax.train.config.PRESET_LR: small 3e-4, paper 1e-5; DAgger: its teacher-forced run's)")
    ap.add_argument("--dagger-schedule", default="dagger", choices=("dagger", "alternating", "two_stage"),
                    help="on-policy schedule of the dagger / combined rows (from the teacher-forced checkpoint)")
    ap.add_argument("--dagger-iterations", type=int, default=10)
    ap.add_argument("--dagger-rollout-batch", type=int, default=64)
    ap.add_argument("--dagger-train-steps", type=int, default=8)
    ap.add_argument("--dagger-buffer", type=int, default=256, help="DAgger aggregation buffer (episodes)")
    ap.add_argument("--dagger-ckpt-every", type=int, default=3,
                    help="DAgger checkpoint (params, optimiser, buffer) every this many iterations, so a "
                         "cut step resumes there (0: only at the end and on SIGTERM)")
    ap.add_argument("--dagger-frame-dtype", default="float32", choices=("float32", "bfloat16"),
                    help="storage dtype of the DAgger buffer's frames (bfloat16 halves its memory and "
                         "checkpoints; the default float32 adds no flag to the step)")
    ap.add_argument("--gen-batch", type=int, default=1024)
    ap.add_argument("--eval-batch", type=int, default=256)
    ap.add_argument("--train-houses", type=int, default=64)
    ap.add_argument("--eval-houses", type=int, default=16)
    ap.add_argument("--bank-episodes", type=int, default=256)
    ap.add_argument("--policy", default="auto", help="locomotion policy: auto | standing | PATH.npz")
    ap.add_argument("--matmul-precision", default=None, choices=MATMUL_PRECISIONS,
                    help="the navigator's matmul / conv precision in training, DAgger and evaluation "
                         "(default: the runners' float32 'highest'); the physics keep float32")
    ap.add_argument("--allow-collapsed", action="store_true",
                    help="go on when a teacher-forced run's validation predictions collapsed onto one action "
                         "(default: stop there with an error)")
    ap.add_argument("--dry-run", action="store_true", help="print the steps, run nothing")
    ap.add_argument("--table-only", action="store_true", help="rebuild the table from the reports in OUT")
    ap.add_argument("--merge", nargs="*", default=[], help="other ablation OUT folders to merge into the table")
    ap.add_argument("--adopt", default="", metavar="FILE.json",
                    help="teacher-forced runs trained elsewhere to use as their .train steps (see above)")
    ap.add_argument("overrides", nargs="*", help="generate_dataset config overrides (after --)")
    args = ap.parse_args(argv)
    args.tasks = _csv(args.tasks, TASKS, "--tasks")
    args.rows = _csv(args.rows, ROWS, "--rows")
    for k in ("train_episodes", "eval_episodes", "iterations", "batch_size", "dagger_iterations",
              "dagger_rollout_batch", "dagger_train_steps", "dagger_buffer", "gen_batch", "eval_batch", "t_buckets",
              "train_houses", "eval_houses", "bank_episodes"):
        if getattr(args, k) < 1:
            raise SystemExit(f"error: --{k.replace('_', '-')}={getattr(args, k)}: must be an integer >= 1")
    if args.dagger_ckpt_every < 0:
        raise SystemExit(f"error: --dagger-ckpt-every={args.dagger_ckpt_every}: must be an integer >= 0")
    if args.t_buckets > 64:
        raise SystemExit(f"error: --t-buckets={args.t_buckets}: must be an integer in [1, 64]")
    if args.class_weights is not None:  # one weight per action of every task's navigator
        from vln_jax.config import ConfigError
        from vln_jax.train.config import parse_class_weights

        counts = {4 if t == "long_horizon" else 3 for t in args.tasks}
        if len(counts) > 1:
            raise SystemExit(f"error: --class-weights={args.class_weights}: r2r navigators have 3 actions and "
                             f"long-horizon ones 4: run the tasks separately (--tasks)")
        try:
            parse_class_weights(args.class_weights, "--class-weights", counts.pop())
        except ConfigError as e:
            raise SystemExit(f"error: {e}") from None
    if args.mirror is not None and not 0.0 <= args.mirror <= 1.0:
        raise SystemExit(f"error: --mirror={args.mirror}: must be a probability in [0, 1]")
    if args.prev_action == "stop" and "r2r" in args.tasks:  # refused before any dataset is made
        raise SystemExit("error: --prev-action stop: r2r navigators have no Stop action (3 actions); "
                         "use --tasks long_horizon")
    args.work = args.work or os.path.join(args.out, "work")
    return args


def plan(args: argparse.Namespace) -> list[Step]:
    """The steps of the run, in order (generation, then per row: teacher forcing, DAgger, evaluation)."""
    w = args.work
    opt = () if args.lr is None else ("--lr", repr(args.lr))  # the training steps' optimiser / loss flags
    opt += () if args.class_weights is None else ("--class-weights", args.class_weights)
    opt += () if not args.mirror else ("--mirror", repr(args.mirror))
    mp = () if args.matmul_precision is None else ("--matmul-precision", args.matmul_precision)
    steps: list[Step] = []
    for task in args.tasks:
        train_d, eval_d = os.path.join(w, f"{task}_train"), os.path.join(w, f"{task}_eval")
        for name, n, d, seed, houses in (("train", args.train_episodes, train_d, 0, args.train_houses),
                                          ("eval", args.eval_episodes, eval_d, 1, args.eval_houses)):
            steps.append(Step(f"{task}.gen_{name}", (
                "experiments.generate_dataset", "--episodes", str(n), "--out", d, "--task", task,
                "--seed", str(seed), "--houses", str(houses), "--batch", str(args.gen_batch), "--preset",
                args.world, *(() if args.policy == "auto" else ("--policy", args.policy)), "--no-progress",
                *args.overrides)))
        rows = list(args.rows)
        for r in args.rows:  # a row built on another's teacher-forced run needs that row too
            dep = ROW_SPECS[r].tf_of
            if dep and dep not in rows:
                rows.insert(rows.index(r), dep)
        for r in rows:
            spec = ROW_SPECS[r]
            tf = tf_run(args, task, r)
            if not spec.tf_of:
                steps.append(Step(f"{task}.{r}.train", (
                    "experiments.train_navigator", "--data", train_d, "--out", tf, "--preset", args.preset,
                    "--iterations", str(args.iterations), "--batch-size", str(args.batch_size),
                    "--t-buckets", str(args.t_buckets), "--memory", spec.memory, *opt, *mp,
                    *prev_action_argv(args.prev_action), "--no-progress"),
                    keep=tf))
            final = tf
            if spec.dagger:
                final = os.path.join(w, f"{task}.{r}.dagger")
                steps.append(Step(f"{task}.{r}.dagger", (
                    "experiments.train_dagger", "--data", train_d, "--out", final, "--init", os.path.join(tf, "checkpoints", "best"),
                    "--episodes", str(args.train_episodes), "--policy", args.policy, "--schedule", args.dagger_schedule,
                    "--iterations", str(args.dagger_iterations),
                    "--rollout-batch", str(args.dagger_rollout_batch), "--train-steps", str(args.dagger_train_steps),
                    "--buffer-capacity", str(args.dagger_buffer), "--batch-size", str(args.batch_size),
                    "--ckpt-every", str(args.dagger_ckpt_every),
                    *(["--frame-dtype", args.dagger_frame_dtype] if args.dagger_frame_dtype != "float32" else []),
                    *opt, *mp, "--no-progress"), clear=final, keep=final))
            ev = ["experiments.evaluate", "--checkpoint", final, "--data", eval_d, "--split", EVAL_SPLIT[task],
                  "--episodes", str(args.eval_episodes), "--batch", str(args.eval_batch), "--policy", args.policy,
                  "--out", os.path.join(args.out, "eval", f"{task}.{r}"), "--videos", "1", "--maps", "2",
                  *mp, "--no-progress"]
            if spec.bank:
                ev += ["--bank", train_d, "--bank-episodes", str(args.bank_episodes)]
            if r in args.rows:
                steps.append(Step(f"{task}.{r}.eval", tuple(ev)))
        if task == "long_horizon":  # the reference row: what standing still scores on these tasks
            steps.append(Step(f"{task}.{FLOOR_ROW}.eval", (
                "experiments.evaluate", "--agent", "stop", "--data", eval_d, "--split", EVAL_SPLIT[task],
                "--episodes", str(args.eval_episodes), "--batch", str(args.eval_batch), "--policy", args.policy,
                "--out", os.path.join(args.out, "eval", f"{task}.{FLOOR_ROW}"), "--videos", "0", "--maps", "0",
                "--no-progress")))
    return steps


def prev_action_argv(feed: str | None) -> tuple[str, ...]:
    """train_navigator's flags for ``--prev-action [FEED]`` (None: not fed). Every action is the
    bare flag, as before the feed existed, so those steps' markers still match."""
    return () if feed is None else ("--prev-action",) if feed == "all" else ("--prev-action", feed)


def prev_action_feed_of(argv: tuple[str, ...] | list[str]) -> str:
    """The ``navigator.prev_action_feed`` a train step's argv asks for ("all" without the flag)."""
    a = list(argv)
    i = a.index("--prev-action") + 1 if "--prev-action" in a else len(a)
    return a[i] if i < len(a) and a[i] in ("all", "stop") else "all"


def tf_run(args: argparse.Namespace, task: str, row: str) -> str:
    """The teacher-forced run folder a row starts from."""
    return os.path.join(args.work, f"{task}.{ROW_SPECS[row].tf_of or row}.tf")


def _done_marker(step: Step, out: str, log) -> dict | None:  # noqa: ANN001
    """The step's marker when it is done (with the same flags), else None."""
    marker = os.path.join(out, "steps", f"{step.name}.json")
    if not os.path.exists(marker):
        return None
    done = json.load(open(marker))
    if done["argv"] != list(step.argv):
        raise RuntimeError(f"step {step.name} was done with other flags ({marker}: "
                           f"{' '.join(done['argv'])}); use another --out, or delete the marker and the "
                           f"step's outputs to redo it")
    log(f"{step.name}: done ({done['seconds']:.0f} s), skipped")
    return done


def _keep_run_files(run_dir: str, out: str) -> None:
    """Copy a run folder's logs / plots / config to ``out/runs/<its name>`` (the checkpoints stay)."""
    dst = os.path.join(out, "runs", os.path.basename(os.path.normpath(run_dir)))
    os.makedirs(dst, exist_ok=True)
    for f in KEPT_FILES:
        if os.path.exists(os.path.join(run_dir, f)):
            shutil.copy(os.path.join(run_dir, f), dst)


def run_step(step: Step, out: str, log=print) -> dict:  # noqa: ANN001
    """Run one step unless its marker says it is done; returns the marker."""
    done = _done_marker(step, out, log)
    if done is not None:
        return done
    marker = os.path.join(out, "steps", f"{step.name}.json")
    started = os.path.join(out, "steps", f"{step.name}.started.json")
    if step.clear and os.path.isdir(step.clear) and _started_argv(started) != list(step.argv):
        shutil.rmtree(step.clear)  # a partial run with other flags: start it again
    _write_json(started, {"name": step.name, "argv": list(step.argv)})  # a rerun resumes the step
    os.makedirs(os.path.join(out, "logs"), exist_ok=True)
    logp = os.path.join(out, "logs", f"{step.name}.log")
    t0 = time.perf_counter()
    with open(logp, "w") as f:
        rc = call_forwarding_sigterm([sys.executable, "-m", *step.argv], f)
    sec = time.perf_counter() - t0
    tail = open(logp).read().strip().splitlines()[-1:] or [""]
    log(f"{step.name}: rc={rc} {sec:.0f} s  {tail[0][:160]}")
    if rc != 0:
        raise RuntimeError(f"step {step.name} failed (rc={rc}); its log: {logp}")
    if step.keep:  # the checkpoints stay in --work; the small files travel with OUT
        _keep_run_files(step.keep, out)
    done = {"name": step.name, "rc": rc, "seconds": sec, "argv": list(step.argv)}
    _write_json(marker, done)
    os.remove(started)
    return done


ADOPT_FIELDS = {"step": str, "run": str, "seconds": (int, float), "where": str}


def read_adopt(path: str, steps: list[Step]) -> dict[str, dict]:
    """``{step name: entry}`` of this run's steps from an ``--adopt`` file (one file can serve
    runs of other --rows / --tasks: entries of steps this run does not have are left out);
    SystemExit naming the entry and field when it is malformed or names no teacher-forced step."""
    def bad(msg: str) -> SystemExit:
        return SystemExit(f"error: --adopt {path}: {msg}")

    try:
        with open(path) as f:
            entries = json.load(f)
    except (OSError, ValueError) as e:
        raise bad(f"cannot be read as JSON ({e})") from None
    if not isinstance(entries, list):
        raise bad("must be a JSON list of {" + ", ".join(ADOPT_FIELDS) + "} objects")
    trains = [s.name for s in steps if s.name.endswith(".train")]
    out: dict[str, dict] = {}
    seen: set[str] = set()
    for i, e in enumerate(entries):
        for k, typ in ADOPT_FIELDS.items():
            if not isinstance(e, dict) or not isinstance(e.get(k), typ) or isinstance(e.get(k), bool):
                raise bad(f"entry {i}: field {k!r} must be a {getattr(typ, '__name__', 'number')}")
        if e["step"] not in {f"{t}.{r}.train" for t in TASKS for r in ROWS}:
            raise bad(f"entry {i}: step {e['step']!r} is not a teacher-forced step (<task>.<row>.train, "
                      f"task in {list(TASKS)}, row in {list(ROWS)})")
        if not e["seconds"] > 0:
            raise bad(f"entry {i}: field 'seconds' = {e['seconds']}: must be > 0 (the run's wall time)")
        if e["step"] in seen:
            raise bad(f"entry {i}: step {e['step']!r} is listed twice")
        seen.add(e["step"])
        if e["step"] in trains:
            out[e["step"]] = e
    return out


def _flag(step: Step, name: str) -> str | None:
    """The value of ``name`` in the step's flags (None when it is not given)."""
    a = step.argv
    return a[a.index(name) + 1] if name in a else None


def adoption_mismatches(step: Step, run: str) -> list[str]:
    """What differs between the finished run folder ``run`` and the teacher-forced ``step``
    (empty when ``run`` is that step's run, trained elsewhere); a missing or damaged
    ``checkpoints/best`` is one of them."""
    from vln_jax.model.navigator import preset as nav_preset
    from vln_jax.train import checkpoint as ck
    from vln_jax.train.config import default_lr

    try:
        ck.verify(os.path.join(run, "checkpoints", "best"), opt_state=False)
        with open(os.path.join(run, "config.json")) as f:
            cfg = json.load(f)
        with open(os.path.join(_flag(step, "--data"), "manifest.json")) as f:
            want_hash = json.load(f)["dataset_hash"]
        with open(os.path.join(run, "log.jsonl")) as f:
            iters = [r["iter"] for r in map(json.loads, f) if r.get("kind") == "train"]
    except (OSError, ValueError, KeyError, ck.CheckpointError) as e:
        return [f"not a finished train_navigator run ({e})"]
    tr, nav, preset = cfg.get("train", {}), cfg.get("navigator", {}), _flag(step, "--preset")
    ref = nav_preset(preset)
    lr = float(_flag(step, "--lr") or default_lr(preset))
    checks = [("train.dataset_hash (the --data dataset)", tr.get("dataset_hash"), want_hash),
              ("train.iterations", tr.get("iterations"), int(_flag(step, "--iterations"))),
              ("last logged iteration", max(iters, default=0), int(_flag(step, "--iterations"))),
              ("train.batch_size", tr.get("batch_size"), int(_flag(step, "--batch-size"))),
              ("train.t_buckets", tr.get("t_buckets", 1), int(_flag(step, "--t-buckets"))),
              ("train.matmul_precision", tr.get("matmul_precision"), _flag(step, "--matmul-precision")),
              ("navigator.memory", nav.get("memory"), _flag(step, "--memory")),
              ("navigator.prev_action", bool(nav.get("prev_action", False)), "--prev-action" in step.argv),
              ("navigator.prev_action_feed", nav.get("prev_action_feed", "all"), prev_action_feed_of(step.argv)),
              (f"navigator sizes (--preset {preset})",
               [nav.get("language", {}).get(k) for k in ("hidden_size", "num_layers")]
               + [nav.get("lxrt_layers"), nav.get("vision", {}).get("image_height")],
               [ref.language.hidden_size, ref.language.num_layers, ref.lxrt_layers, ref.vision.image_height])]
    out = [f"{what}: {have!r}, the step wants {want!r}" for what, have, want in checks if have != want]
    have_lr = cfg.get("optim", {}).get("lr")
    if have_lr is None or abs(have_lr - lr) > 1e-12 * max(1.0, lr):
        out.append(f"optim.lr: {have_lr!r}, the step wants {lr!r}")
    want_w = _flag(step, "--class-weights")
    want_w = None if want_w is None else [float(v) for v in want_w.split(",")]
    have_w = cfg.get("optim", {}).get("class_weights")
    if (None if have_w is None else [float(v) for v in have_w]) != want_w:
        out.append(f"optim.class_weights: {have_w!r}, the step wants {want_w!r}")
    want_m, have_m = float(_flag(step, "--mirror") or 0.0), float(cfg.get("optim", {}).get("mirror", 0.0))
    if have_m != want_m:
        out.append(f"optim.mirror: {have_m!r}, the step wants {want_m!r}")
    return out


def adopt_step(step: Step, entry: dict, out: str, log=print) -> dict:  # noqa: ANN001
    """Use ``entry['run']`` (trained elsewhere) as the teacher-forced ``step``; returns its marker."""
    done = _done_marker(step, out, log)
    if done is not None:
        return done
    run, dst = entry["run"], step.keep
    diff = adoption_mismatches(step, run)
    if diff:
        raise RuntimeError(f"--adopt {step.name}: {run} is not this step's run: " + "; ".join(diff))
    if os.path.realpath(run) != os.path.realpath(dst):
        if os.path.exists(dst) and adoption_mismatches(step, dst):  # e.g. a copy cut short
            raise RuntimeError(f"--adopt {step.name}: {dst} exists and is not that run; remove it")
        if not os.path.exists(dst):
            shutil.copytree(run, dst)
    _keep_run_files(dst, out)
    done = {"name": step.name, "rc": 0, "seconds": float(entry["seconds"]), "argv": list(step.argv),
            "adopted": {"run": os.path.abspath(run), "where": entry["where"]}}
    _write_json(os.path.join(out, "steps", f"{step.name}.json"), done)
    log(f"{step.name}: adopted {run} (trained on {entry['where']}, {entry['seconds']:.0f} s)")
    return done


def call_forwarding_sigterm(argv: list[str], logf) -> int:  # noqa: ANN001
    """Run ``argv`` (output to ``logf``) and return its exit code. A SIGTERM to this process
    (``timeout``, ``kill``, a scheduler's pre-emption) is passed on to the child, which
    checkpoints and stops at its next step boundary; this process then waits for it and exits
    with 143, so the killed table resumes inside that step instead of leaving an orphan that
    still writes into --work."""
    child = subprocess.Popen(argv, stdout=logf, stderr=subprocess.STDOUT)
    stopped: list[int] = []

    def forward(signum, _frame):  # noqa: ANN001
        stopped.append(signum)
        child.send_signal(signum)

    previous = signal.signal(signal.SIGTERM, forward)
    try:
        rc = child.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stopped:
        print(f"SIGTERM: the running step stopped with rc={rc}; a rerun resumes it", file=sys.stderr)
        raise SystemExit(128 + signal.SIGTERM)
    return rc


def refuse_collapsed(step: Step) -> None:
    """RuntimeError when a teacher-forced step's validation predictions collapsed onto one action:
    every row built on it would only measure that action, so the table stops here (the step
    stays done; rerun with other --lr / --iterations in another --out, or --allow-collapsed)."""
    from vln_jax.train.val_report import read_summary  # numpy only

    path = os.path.join(step.keep, "confusion.json")
    s = read_summary(path)
    if s is not None and s["collapsed"]:
        raise RuntimeError(
            f"step {step.name}: the teacher-forced navigator collapsed onto '{s['dominant_prediction']}' "
            f"(validation accuracy {s['accuracy']:.3f}, majority-class floor {s['majority_accuracy']:.3f}; "
            f"{path}); the rows built on it would measure that action alone. Use a larger --lr or more "
            f"--iterations (in another --out), or --allow-collapsed to go on anyway")


def _write_json(path: str, obj: dict) -> None:
    from vln_jax.data.shards import write_json  # atomic (temp file + rename); no jax import

    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_json(path, obj)


def _started_argv(path: str) -> list[str] | None:
    """The flags of the unfinished try of a step (None if there was none, or it is unreadable)."""
    try:
        with open(path) as f:
            return json.load(f)["argv"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    from vln_jax.eval import ablation_table as T

    if not args.table_only:
        steps = plan(args)
        adopted = read_adopt(args.adopt, steps) if args.adopt else {}
        if args.dry_run:
            for s in steps:
                how = f"adopt {adopted[s.name]['run']}" if s.name in adopted else "python -m " + " ".join(s.argv)
                print(s.name, how)
            return 0
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "config.json"), "w") as f:
            json.dump({k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}, f, indent=1)
        try:
            for s in steps:
                if s.name in adopted:
                    adopt_step(s, adopted[s.name], args.out)
                else:
                    run_step(s, args.out)
                if s.name.endswith(".train") and not args.allow_collapsed:
                    refuse_collapsed(s)
        except RuntimeError as e:
            print(f"error: {e}", file=sys.stderr)
            T.write_table([args.out, *args.merge], args.out)
            return 1
    table = T.write_table([args.out, *args.merge], args.out)
    print(open(os.path.join(args.out, "table.md")).read() if table["rows"] else "no evaluation reports yet")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
