"""Train the navigator by teacher forcing on Go2-Matterport episode folders.

    python -m experiments.train_navigator --data data/go2_matterport --out runs/nav \
        [--preset small|paper] [--iterations 1000] [--batch-size 8] [--val-every 100] \
        [--ckpt-every 100] [--seed 0] [--lr 1e-5]

Rerunning with the same --out resumes from its newest checkpoint.
"""

from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", required=True, help="folder of episode folders")
    ap.add_argument("--out", required=True, help="run folder (checkpoints, log, plots)")
    ap.add_argument("--preset", default="small", choices=("small", "paper"))
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--ckpt-every", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=None, help="AdamW lr (default: OptimConfig's)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from vln_jax.model.navigator import preset
    from vln_jax.train.config import OptimConfig
    from vln_jax.train.loop import train

    ocfg = OptimConfig() if args.lr is None else OptimConfig(lr=args.lr)
    out = train(preset(args.preset), args.data, args.out, iterations=args.iterations,
                batch_size=args.batch_size, val_every=args.val_every, ckpt_every=args.ckpt_every,
                seed=args.seed, progress=not args.no_progress, optim_cfg=ocfg)
    v = out["val"]
    print(f"val loss {v['loss']:.4f} accuracy {v['accuracy']:.3f} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
