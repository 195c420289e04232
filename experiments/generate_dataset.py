"""Generate an expert dataset (R2R-style or long-horizon) into native shards; resumable.

    python -m experiments.generate_dataset --episodes N --out DIR [--task r2r|long_horizon]
        [--batch B] [--chunk Q] [--houses H] [--seed S] [--policy auto|PATH|standing] [--store-images]
        [--export go2_matterport|vlnce ...] [--preset paper|small] [--vocab vocab.txt]
        [--max-shards K] [--no-progress] [--deterministic-gpu] [--devices N|all] [config overrides]

Config overrides are DatasetConfig fields, e.g. ``--task.min_distance 5``,
``--nav.camera.width 64``, ``scene.max_rooms=5``, ``--expert.spacing 0.4``.
The same seed and config give the same dataset (manifest ``dataset_hash``); rerunning with the
same --out resumes a killed run; an --out holding a different dataset is refused.
``--policy auto`` (the default): the shipped policy for a new --out; resuming one, the policy file
under ``data/policies/*/policy.npz`` whose sha256 that dataset recorded (so a set generated
before the shipped policy changed resumes with its own gait), else the shipped one.
Writes DIR/manifest.json, config.json, vocab.txt, shard_*.npz, stats.json, stats.png and the
exports (DIR/go2_matterport/, DIR/vlnce/episodes.json.gz).
``--devices N|all``: one chunk per local device at a time (``vln_jax.data.multi_device``;
--batch and --chunk stay per device, the same episodes as with one device:
actions, outcomes and RGB equal, float fields equal to a few ulps, as the sharded rollout is another XLA
program).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

DEFAULT_POLICY = "data/policies/go2_joystick/policy.npz"


def build_config(args: argparse.Namespace, overrides: list[str]):  # noqa: ANN201
    from vln_jax import config as C
    from vln_jax.data.generate import DatasetConfig
    from vln_jax.nav.env import NavConfig
    from vln_jax.nav.tasks import TaskConfig

    world = C.preset(args.preset)
    base = DatasetConfig(
        episodes=args.episodes, seed=args.seed, batch=args.batch, chunk=args.chunk, houses=args.houses,
        store_images=args.store_images, scene=world.scene, physics=world.physics,
        task=TaskConfig(task=args.task),
        nav=NavConfig(long_horizon=args.task == "long_horizon", camera=world.camera, geodesic=world.geodesic))
    return C.apply_overrides(base, overrides)


def resolve_policy(spec: str, out: str) -> str:
    """``auto``: the policy file whose sha256 the dataset already in ``out`` recorded (a resume),
    when one under ``data/policies`` has it, else :data:`DEFAULT_POLICY`; other specs unchanged."""
    if spec != "auto":
        return spec
    from vln_jax.data import shards as S
    from vln_jax.eval.run import policy_for_sha

    if not os.path.exists(S.manifest_path(out)):
        return DEFAULT_POLICY
    try:
        sha = S.load_manifest(out).config.get("policy_sha256", "")
    except (S.DatasetError, OSError, ValueError):
        return DEFAULT_POLICY  # the resume check then names what is wrong with the folder
    return "standing" if sha == "standing" else (policy_for_sha(sha) or DEFAULT_POLICY)


def load_policy(path: str):  # noqa: ANN201
    """(PolicyParams, sha256, action_scale or None). ``standing``: all-zero weights (smoke runs)."""
    from vln_jax.data.generate import standing_policy
    from vln_jax.data.shards import sha256_file
    from vln_jax.locomotion.env import OBS_SIZE
    from vln_jax.locomotion.policy import load_policy as _load

    if path == "standing":
        return standing_policy(), "standing", None
    if not os.path.isfile(path):
        raise SystemExit(
            f"error: --policy {path}: locomotion policy file not found. Train it with `make locomotion` "
            f"(writes {DEFAULT_POLICY}) or pass --policy PATH (or --policy standing for a smoke run: the "
            f"robot stands, so only trivially short tasks succeed)")
    params, meta = _load(path, obs_size=OBS_SIZE)
    return params, sha256_file(path), meta.get("action_scale")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--episodes", type=int, required=True, help="episodes to keep (successful expert episodes)")
    ap.add_argument("--out", required=True, help="dataset folder (resumed if it holds this dataset)")
    ap.add_argument("--task", default="r2r", help="r2r | long_horizon")
    ap.add_argument("--batch", type=int, default=1024, help="envs stepped together")
    ap.add_argument("--chunk", type=int, default=0, help="attempts per rollout call = per shard (0: 4 x batch)")
    ap.add_argument("--houses", type=int, default=64, help="house pool size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="auto",
                    help="locomotion policy .npz, 'standing', or 'auto' (the shipped one; resuming --out: the "
                         "one whose sha256 that dataset recorded)")
    ap.add_argument("--store-images", action="store_true", help="store frames (default: re-render on load)")
    ap.add_argument("--export", action="append", default=[], help="go2_matterport | vlnce (repeatable)")
    ap.add_argument("--preset", default="paper", help="world preset: paper (224x224) | small")
    ap.add_argument("--vocab", default=None, help="vocab.txt for the tokens (default: built from the templates)")
    ap.add_argument("--max-shards", type=int, default=None, help="stop after this many shards (resume later)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--deterministic-gpu", action="store_true",
                    help="XLA deterministic GPU ops (scatter-adds in MJX are otherwise order-dependent)")
    ap.add_argument("--devices", default=None,
                    help="generate over N local devices (or 'all'), one chunk per device at a time; "
                         "--batch/--chunk are per device (default: one device)")
    args, rest = ap.parse_known_args(argv)
    if args.deterministic_gpu:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_deterministic_ops=true").strip()
    os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")  # physics and policy in full fp32
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    from vln_jax.config import ConfigError
    from vln_jax.data import exports as X
    from vln_jax.data import generate as G
    from vln_jax.data import shards as S
    from vln_jax.data import stats

    try:
        cfg = build_config(args, rest)
        exports = X.check_exports([e for x in args.export for e in x.split(",") if e], cfg.long_horizon)
        if args.max_shards is not None and args.max_shards < 1:
            raise ConfigError(f"--max-shards={args.max_shards}: must be an integer >= 1")
        if args.vocab and not os.path.isfile(args.vocab):
            raise ConfigError(f"--vocab {args.vocab}: file not found")
        policy, sha, scale = load_policy(resolve_policy(args.policy, args.out))
        cfg = dataclasses.replace(cfg, policy_sha256=sha)
        if scale is not None:
            cfg = dataclasses.replace(cfg, nav=dataclasses.replace(cfg.nav, action_scale=float(scale)))
        G.check_out_dir(args.out, cfg)  # a different dataset is refused before any house is built
        if args.devices is None:
            m = G.generate(cfg, args.out, policy, max_shards=args.max_shards, progress=not args.no_progress,
                           vocab=args.vocab)
        else:
            from vln_jax.data import multi_device as MD

            try:
                MD.local_mesh(args.devices)
            except ValueError as e:
                raise ConfigError(f"--devices {args.devices}: {e}") from None
            m = MD.generate_parallel(cfg, args.out, policy, devices=args.devices, max_shards=args.max_shards,
                                     progress=not args.no_progress, vocab=args.vocab)
            args.out = MD.process_out(args.out)  # multi-process: this process's own folder
    except (ConfigError, S.DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    doc = m.to_dict()
    rate = doc["expert_success_rate"]
    print(f"{args.out}: {m.episodes}/{cfg.episodes} episodes in {len(m.shards)} shards, expert success rate "
          f"{rate:.1%} over {m.attempts} attempts, dataset_hash {doc['dataset_hash'][:16]}"
          + ("" if m.complete else " (incomplete: rerun to resume)"))
    if not m.complete:
        return 0
    eps, errors = S.load_dataset(args.out, images=False)
    for err in errors:
        print(f"warning: {err}", file=sys.stderr)
    js, png = stats.write_report(args.out, eps, doc)
    print(f"stats: {js}, {png}")
    if "go2_matterport" in exports:
        eps_i, _ = S.load_dataset(args.out, images=True)
        paths = X.export_go2_matterport(eps_i, cfg, os.path.join(args.out, "go2_matterport"))
        print(f"exported {len(paths)} VLN-Go2-Matterport folders to {os.path.join(args.out, 'go2_matterport')}")
    if "vlnce" in exports:
        p = X.export_vlnce(eps, cfg, os.path.join(args.out, "vlnce", "episodes.json.gz"))
        print(f"exported VLN-CE episodes to {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
