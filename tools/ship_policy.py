"""Assemble data/policies/go2_joystick from a multi-stage locomotion training (record of how the
shipped policy was made; session 4, 2026-12-12).

    python tools/ship_policy.py FINAL_RUN_DIR STAGES_JSON [--dest data/policies/go2_joystick]
        [--weights FINAL_RUN_DIR/snapshots/policy_<steps>.npz]

FINAL_RUN_DIR is the ``--out`` of the last stage (policy.npz, train_state.npz, log.jsonl).
``--weights`` ships one of its eval snapshots instead of the final policy.npz (the one
``python -m bench.turn_probe FINAL_RUN_DIR/snapshots/*.npz --seconds 6 --envs 64`` picks; its
``env_steps`` must then be the last stage's ``end_steps``); train_state.npz stays the run's
final state.
STAGES_JSON lists every stage: machine, commit, command, config overrides, start/end env steps,
wall seconds, log path. The policy's meta ``config`` is reset to the paper preset (the env the
policy is evaluated and used in: 4 house proxies, 16 houses), because a fine-tune stage may
have used a cheaper training env (flat floor, 1 proxy); ``meta["training_stages"]`` keeps what
each stage really ran. Copies the final weights, train state, the per-stage logs (concatenated
in ``log.jsonl`` with ``stage`` and ``steps_total`` fields), writes ``training_stages.json``,
``policy.config.json`` (paper preset) and ``reward.png`` (eval reward against total steps).
"""

import argparse
import dataclasses
import json
import os
import shutil
import sys

from vln_jax.config import save_json, to_dict
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.locomotion.config import preset


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("final_run")
    ap.add_argument("stages_json")
    ap.add_argument("--dest", default="data/policies/go2_joystick")
    ap.add_argument("--weights", default=None, help="an eval snapshot to ship instead of FINAL_RUN/policy.npz")
    a = ap.parse_args(argv)
    stages = json.load(open(a.stages_json))
    params, meta = P.load_policy(a.weights or os.path.join(a.final_run, "policy.npz"), obs_size=E.OBS_SIZE)
    if meta.get("env_steps") != stages[-1]["end_steps"]:
        raise SystemExit(f"policy env_steps {meta.get('env_steps')} != last stage end_steps "
                         f"{stages[-1]['end_steps']}")
    cfg = preset("paper")
    symmetry = meta.get("symmetry", "none")  # the network the final run trained, kept
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, policy_symmetry=symmetry))
    meta = {**meta, "config": to_dict(cfg), "training_stages": stages}
    os.makedirs(a.dest, exist_ok=True)
    P.save_policy(os.path.join(a.dest, "policy.npz"), params, meta)
    shutil.copyfile(os.path.join(a.final_run, "train_state.npz"), os.path.join(a.dest, "train_state.npz"))
    save_json(cfg, os.path.join(a.dest, "policy.config.json"))
    with open(os.path.join(a.dest, "training_stages.json"), "w") as f:
        json.dump(stages, f, indent=2)
        f.write("\n")
    rows = []
    for i, st in enumerate(stages):
        for line in open(st["log"]):
            r = json.loads(line)
            r.setdefault("steps_total", r["steps"] + st["start_steps"])
            r["stage"] = i + 1
            rows.append(r)
    log = os.path.join(a.dest, "log.jsonl")
    with open(log, "w") as f:
        for r in rows:
            f.write(json.dumps(r, sort_keys=True) + "\n")
    _plot(rows, stages, os.path.join(a.dest, "reward.png"))
    print(f"shipped {a.dest}: env_steps={meta['env_steps']}, {len(stages)} stages, {len(rows)} evals")
    return 0


def _plot(rows: list[dict], stages: list[dict], png: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, st in enumerate(stages):
        rs = [r for r in rows if r["stage"] == i + 1]
        ax.plot([r["steps_total"] / 1e6 for r in rs], [r["reward"] for r in rs], marker="o",
                label=f"stage {i + 1}: {st['machine']}")
    ax.set_xlabel("env steps (M)")
    ax.set_ylabel("eval episode reward")
    ax.set_title("Go2 joystick PPO (eval reward; stages differ in eval commands)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
