"""Write one procedural house: MJCF (with the Go2 in it), a top-down map, a JSON spec, frames.

    python -m experiments.scene --seed 3 --out DIR [--frames K] [--preset paper|small]
                                [--camera.width 128 --camera.mount mast ...]

Outputs in DIR:
  house.xml        MJCF: the Go2 standing on free floor in the house (open it in MuJoCo's viewer)
  map.png          top-down map, rooms named, objects labelled, frame poses as arrows
  house.json       the house spec, the full config, and for every frame its camera pose
                   (position, quaternion wxyz, world frame), intrinsics and file names
  frames/rgb_K.png, frames/depth_K.npy (float32 metres), frames/semantic_K.npy (int32
  [H, W, 3]: object id, category id, region id) and frames/semantic_K.png (colour-coded)
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from vln_jax.config import WorldConfig, apply_overrides, preset


def parse(argv: list[str]) -> tuple[argparse.Namespace, WorldConfig]:
    p = argparse.ArgumentParser(
        prog="python -m experiments.scene",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--frames", type=int, default=0, help="rendered frames from random free-floor poses"
    )
    p.add_argument("--preset", default="paper")
    args, rest = p.parse_known_args(argv)
    if args.frames < 0:
        p.error(f"--frames={args.frames}: must be >= 0")
    if args.seed < 0:
        p.error(f"--seed={args.seed}: must be >= 0")
    return args, apply_overrides(preset(args.preset), rest)


def main(argv: list[str] | None = None) -> dict:
    args, cfg = parse(sys.argv[1:] if argv is None else argv)
    from vln_jax.world import export

    os.makedirs(args.out, exist_ok=True)
    summary = export.write_scene(args.seed, cfg, args.out, n_frames=args.frames)
    print(json.dumps({k: summary[k] for k in ("mjcf", "map", "spec", "frames")}, indent=1))
    return summary


if __name__ == "__main__":
    main()
