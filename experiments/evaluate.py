"""Closed-loop evaluation of a navigator checkpoint or a baseline on a native dataset.

    python -m experiments.evaluate (--checkpoint PATH | --agent random|forward|oracle|stop)
        --data DIR --split seen|unseen|long_horizon [--episodes N] [--batch B] [--out DIR]
        [--videos K] [--maps M] [--mount head|mast|head,mast] [--policy auto|standing|PATH]
        [--vocab vocab.txt] [--seed S] [--matmul-precision highest|tensorfloat32|default] [--no-progress]
        [--bank TRAIN_DATA [--bank-episodes 256] [--bank-capacity 4096]]

--data: a dataset of evaluation episodes from ``experiments.generate_dataset`` (for unseen
houses, generate it with another --seed than the training data: houses are seed * 1000003 + i).
--checkpoint: a checkpoint folder or a training run folder (its checkpoints/best, else the
latest); its vocab.txt is found in the run folder (or pass --vocab). --split long_horizon needs a
long-horizon dataset and a 4-action checkpoint; seen / unseen need an R2R-style dataset and a
3-action checkpoint. --policy auto: the dataset's locomotion policy (standing, or the file under
data/policies/*/policy.npz with the dataset's policy_sha256, else the shipped
data/policies/go2_joystick/policy.npz). --mount: camera mount(s) to evaluate (default: the
dataset's); results are broken down by mount (and by task length for long-horizon tasks).
--bank: for a checkpoint trained with --memory short_long|combined, the long-term memory (MGDM):
the checkpoint's visual tokens of --bank-episodes training episodes (in its training houses; an
unseen-house evaluation refuses a bank holding evaluation houses) with the expert's actions,
--bank-capacity of them kept, retrieved top-k by cosine similarity and blended into the logits.
--matmul-precision: the navigator's forward inside the rollout only (vln_jax.precision); the
MJX physics and the renderer keep float32 "highest".

Writes DIR/results.json, results.md, config.json, maps/, videos/ and (navigator) attention/.
Exit status 2 with an error naming the problem for bad input (before any rollout).
"""

from __future__ import annotations

import argparse
import os
import sys

from vln_jax.precision import MATMUL_PRECISIONS  # names only: jax is not imported


def parse(argv: list[str]):  # noqa: ANN201
    ap = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="navigator checkpoint folder or run folder")
    who.add_argument("--agent", choices=("random", "forward", "oracle", "stop"),
                     help="a baseline (no checkpoint); stop: Stop at every decision, long-horizon only "
                          "(the stand-still floor of ISR / CSR / CGT)")
    ap.add_argument("--data", required=True, help="native dataset folder of evaluation episodes")
    ap.add_argument("--split", required=True, choices=("seen", "unseen", "long_horizon"))
    ap.add_argument("--episodes", type=int, default=1000, help="the first N episodes of the dataset")
    ap.add_argument("--batch", type=int, default=64, help="episodes rolled out together")
    ap.add_argument("--out", default=None, help="report folder (default out/eval/<agent>_<split>)")
    ap.add_argument("--videos", type=int, default=2, help="episode videos (+ attention plots) per mount")
    ap.add_argument("--maps", type=int, default=4, help="top-down maps per mount")
    ap.add_argument("--mount", default="", help="camera mount(s): head, mast or head,mast (default: the dataset's)")
    ap.add_argument("--policy", default="auto", help="locomotion policy: auto | standing | PATH.npz")
    ap.add_argument("--vocab", default="", help="the checkpoint's vocab.txt (default: found in its run folder)")
    ap.add_argument("--seed", type=int, default=0, help="rng of the random agent")
    ap.add_argument("--bank", default="", help="a memory navigator's long-term bank: its native training dataset")
    ap.add_argument("--bank-episodes", type=int, default=256, help="bank episodes (in the checkpoint's training houses)")
    ap.add_argument("--bank-capacity", type=int, default=4096, help="bank entries (evenly spaced valid steps)")
    ap.add_argument("--matmul-precision", default=None, choices=MATMUL_PRECISIONS,
                    help="the navigator's matmul / conv precision in the rollout (default: the process's "
                         "float32 'highest'; physics and rendering keep it). tensorfloat32: TF32 on a GPU")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")  # physics and policy in fp32
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    from vln_jax.config import ConfigError
    from vln_jax.eval.episodes import EvalError
    from vln_jax.eval.run import EvalConfig, evaluate
    from vln_jax.train.checkpoint import CheckpointError

    agent = "navigator" if args.checkpoint else args.agent
    out = args.out or os.path.join("out", "eval", f"{agent}_{args.split}")
    try:
        mounts = tuple(m for m in args.mount.split(",") if m)
        ecfg = EvalConfig(data=args.data, split=args.split, agent=agent, checkpoint=args.checkpoint or "",
                          episodes=args.episodes, batch=args.batch, out=out, videos=args.videos, maps=args.maps,
                          mounts=mounts, policy=args.policy, vocab=args.vocab, seed=args.seed,
                          bank=args.bank, bank_episodes=args.bank_episodes, bank_capacity=args.bank_capacity,
                          matmul_precision=args.matmul_precision)
        res = evaluate(ecfg, progress=not args.no_progress)
    except (ConfigError, EvalError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    o = res["summary"]["overall"]
    if res["long_horizon"]:
        line = (f"SR {o['sr']:.3f} ISR {o['isr']:.3f} CSR {o['csr']:.3f} CGT {o['cgt']:.3f} TAR {o['tar']:.3f}")
    else:
        line = (f"SR {o['success']:.3f} OSR {o['oracle_success']:.3f} NE {o['ne']:.2f} m SPL {o['spl']:.3f} "
                f"progress {o['progress']:.3f}")
    print(f"{res['agent']} on {res['split']} ({res['episodes']} episodes): {line}")
    print(f"report: {os.path.join(out, 'results.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
