"""On-policy imitation of the navigator (DAgger / LH-VLN alternating / two-stage) on a native dataset.

    python -m experiments.train_dagger --data DIR --out DIR [--schedule dagger|alternating|two_stage]
        [--preset small|paper] [--init CHECKPOINT] [--episodes N] [--policy auto|standing|PATH]
        [--lr LR] [--class-weights W,W,W[,W]] [--mirror P] [--t-max N] [--render-batch 256] [--supervised-device-gib 8] [--no-progress]
        [--iterations 10] [--beta0 1.0] [--beta-decay 0.5] [--rollout-batch 8] [--decisions T]
        [--student greedy|sample] [--temperature 1.0] [--buffer-capacity 64]
        [--buffer-mode reservoir|ring] [--frame-dtype float32|bfloat16] [--train-steps 8]
        [--batch-size 4] [--pretrain-steps 100] [--ckpt-every 0] [--seed 0]
        [--matmul-precision highest|tensorfloat32|default]

--data: a native dataset from ``experiments.generate_dataset`` (R2R-style -> a 3-action
navigator, long-horizon -> 4 actions with stop). Its first --episodes episodes are the training
pool: their houses and goal fields are rebuilt from the seeds, rollouts start from their start
poses and follow their instructions; the stored expert data (re-rendered frames, for the
alternating / two-stage schedules' supervised steps) are the same episodes.
--init: start from a teacher-forced checkpoint (``experiments.train_navigator``; its config and
depth normalisation are used, its vocab must be the dataset's); without it the navigator
starts from ``--preset`` with the depth normalisation of the pool.
--policy auto: the dataset's locomotion policy (standing, or the file under
data/policies/*/policy.npz with the dataset's policy_sha256, else the shipped
data/policies/go2_joystick/policy.npz).
The DaggerConfig flags (``vln_jax.train.dagger``) are checked; a bad value exits with status 2
and names the field. Writes DIR/config.json, log.jsonl (one record per phase), loss.png,
vocab.txt and checkpoints/ (loadable by ``experiments.evaluate --checkpoint DIR``; each also
holds the aggregation buffer, buffer.npz, and the log so far).

Resume: rerunning the same command with the same --out resumes from its newest checkpoint and
continues exactly (no phase lost or logged twice); other flags (or another dataset / --init
checkpoint) exit with status 2 naming the differing field, except --iterations and
--ckpt-every, which may change. SIGTERM (timeout, SLURM pre-emption) finishes the current
phase, checkpoints it and exits with status 143; rerun the command to go on. Checkpoints are
written every --ckpt-every phases (0: only at the end), at the end and on SIGTERM; a hard kill
(SIGKILL, a crash) loses the phases since the last one. Each holds the whole buffer
(``dagger.buffer_file_bytes``); the newest two are kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys


def _dagger_flags(ap: argparse.ArgumentParser) -> list[str]:
    from vln_jax.train.dagger import DaggerConfig

    names = []
    g = ap.add_argument_group("DaggerConfig (defaults: vln_jax.train.dagger.DaggerConfig)")
    for f in dataclasses.fields(DaggerConfig):
        g.add_argument("--" + f.name.replace("_", "-"), dest=f"dagger_{f.name}", default=None,
                       metavar=f.name.upper(), help=f"default {f.default!r}")
        names.append(f.name)
    return names


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    ap = argparse.ArgumentParser(prog="python -m experiments.train_dagger", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    ap.add_argument("--data", required=True, help="native dataset folder (manifest.json)")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--preset", default="small", choices=("small", "paper"))
    ap.add_argument("--init", default="", help="teacher-forced checkpoint folder to start from")
    ap.add_argument("--episodes", type=int, default=1000, help="the first N episodes form the training pool")
    ap.add_argument("--policy", default="auto", help="locomotion policy: auto | standing | PATH.npz")
    ap.add_argument("--lr", type=float, default=None,
                    help="AdamW lr (default: with --init, the lr its teacher-forced run used; else the "
                         "preset's, vln_jax.train.config.PRESET_LR)")
    ap.add_argument("--class-weights", default=None,
                    help="per-action loss weights, one per navigator action (forward,left,right[,stop]), "
                         "e.g. 1,1,1,10 (default: with --init, the weights its teacher-forced run used; "
                         "else unweighted)")
    ap.add_argument("--mirror", type=float, default=None,
                    help="probability in [0, 1] that a training episode (rollout or stored) is fed "
                         "left/right mirrored (vln_jax.train.mirror; default: with --init, what its "
                         "teacher-forced run used; else 0, off)")
    ap.add_argument("--t-max", type=int, default=None, help="steps per stored expert episode (default: longest)")
    ap.add_argument("--render-batch", type=int, default=256, help="cameras per re-render call (stored data)")
    ap.add_argument("--supervised-device-gib", type=float, default=8.0,
                    help="stored expert data go on the device, preprocessed (no host transfer per "
                         "supervised step), when their frames fit in this many GiB; else each "
                         "supervised batch is preprocessed from the host's raw frames when drawn")
    ap.add_argument("--no-progress", action="store_true")
    names = _dagger_flags(ap)
    return ap.parse_args(argv), names


def dagger_config(args: argparse.Namespace, names: list[str]):  # noqa: ANN201
    """The DaggerConfig of the flags (a ConfigError names ``dagger.<field>`` and the flag)."""
    from vln_jax.config import ConfigError, replace_path
    from vln_jax.train.dagger import DaggerConfig

    dcfg = DaggerConfig()
    for n in names:
        v = getattr(args, f"dagger_{n}")
        if v is not None:
            try:
                dcfg = replace_path(dcfg, n, v)
            except ConfigError as e:  # name the section and the flag
                msg = str(e) if str(e).startswith("dagger.") else f"dagger.{e}"
                raise ConfigError(f"{msg} (--{n.replace('_', '-')})") from None
    if not isinstance(args.episodes, int) or args.episodes < 1:
        raise ConfigError(f"--episodes={args.episodes!r}: must be an integer >= 1")
    if not args.supervised_device_gib >= 0:
        raise ConfigError(f"--supervised-device-gib={args.supervised_device_gib!r}: must be >= 0 "
                          f"(0: never hold the stored data on the device)")
    if args.class_weights is not None:  # the format first; the count is checked against the navigator
        from vln_jax.train.config import parse_class_weights

        parse_class_weights(args.class_weights, "--class-weights")
    if args.mirror is not None and not 0.0 <= args.mirror <= 1.0:
        raise ConfigError(f"--mirror={args.mirror!r}: must be a probability in [0, 1]")
    if not os.path.isdir(args.data):
        raise ConfigError(f"--data {args.data}: no such dataset folder")
    return dcfg


def build(args: argparse.Namespace, dcfg, log=print):  # noqa: ANN001, ANN201
    """Everything :func:`vln_jax.train.dagger.train` needs, checked before any heavy work."""
    import jax
    import jax.numpy as jnp

    from vln_jax.eval import episodes as E
    from vln_jax.eval.run import load_policy
    from vln_jax.model import navigator
    from vln_jax.model.tokenizer import Tokenizer
    from vln_jax.nav import env as nav
    from vln_jax.train import checkpoint, loop, shard_data
    from vln_jax.train import dagger as D
    from vln_jax.train.config import OptimConfig, default_lr, parse_class_weights
    from vln_jax.world import physics

    ds = shard_data.load_native(args.data)
    for e in ds.errors:
        log(f"skipped shard: {e}")
    eps = ds.episodes[: args.episodes]
    ds = dataclasses.replace(ds, episodes=eps)
    lh = ds.long_horizon
    tok = Tokenizer.from_vocab(ds.vocab_path)
    params, init_sha = None, None
    if args.init:
        ncfg = loop.checkpoint_navigator_config(args.init)
        shard_data.check_num_actions(ncfg.num_actions, ds)
        params, _ = loop.load_navigator(args.init, ncfg, ds.vocab_path)
        # what --init held (a resumed run must continue from the same start, not just the same path)
        init_sha = checkpoint.verify(args.init, opt_state=False)["files"][checkpoint.PARAMS_FILE]["sha256"]
        lr = loop.checkpoint_lr(args.init) if args.lr is None else args.lr
    else:
        lr = default_lr(args.preset) if args.lr is None else args.lr
        ncfg = dataclasses.replace(navigator.preset(args.preset), num_actions=ds.num_actions)
        norm = shard_data.depth_normalisation(eps)
        ncfg = dataclasses.replace(ncfg, vision=ncfg.vision.replace(depth_mean=norm["mean"], depth_std=norm["std"]))
    if args.class_weights is not None:
        weights = parse_class_weights(args.class_weights, "--class-weights", ncfg.num_actions)
    else:
        weights = loop.checkpoint_class_weights(args.init) if args.init else None
    mirror_p = args.mirror if args.mirror is not None else loop.checkpoint_mirror(args.init) if args.init else 0.0
    ocfg = OptimConfig(lr=lr, class_weights=weights, mirror=mirror_p)  # D.train adds the vocab's mirrored ids
    if tok.vocab_size > ncfg.language.vocab_size:
        raise ValueError(f"{ds.vocab_path}: {tok.vocab_size} ids > navigator language.vocab_size="
                         f"{ncfg.language.vocab_size}")

    dset = ds.config
    policy, policy_name, policy_sha, scale = load_policy(args.policy, dset.policy_sha256)
    nav_cfg = dset.nav if scale is None else dataclasses.replace(dset.nav, action_scale=scale)
    if policy_name == "standing":
        log("warning: standing locomotion policy (all-zero weights): the robot does not walk; a smoke run only")
    env = nav.NavEnv(physics.make_world(dset.physics), policy, nav_cfg)
    D._check_action_space(ncfg, lh)

    toks = [shard_data.episode_tokens(e, tok, ncfg.language.max_len) for e in eps]
    ids = jnp.asarray([t[0] for t in toks], jnp.int32)
    mask = jnp.asarray([t[1] for t in toks], bool)
    houses = E.build_houses(dset, eps, log)
    tables = E.tables(houses, eps, dset.field_slots, ids, mask)
    n, b = len(eps), dcfg.rollout_batch

    def pick(t, key):  # noqa: ANN001, ANN202
        idx = jax.random.choice(key, n, (b,), replace=n < b).astype(jnp.int32)
        return E.gather(t, idx), idx

    supervised = None
    if dcfg.needs_supervised:
        log(f"stored expert data: re-rendering {n} episodes")
        arrays = shard_data.encode_native(ds, tok, ncfg.vision, ncfg.language.max_len, ncfg.num_actions,
                                          args.t_max, args.render_batch)
        gib = D.buffer_bytes(len(arrays), arrays.t_max, ncfg, dcfg.frame_dtype) / 2**30
        on_device = gib <= args.supervised_device_gib
        # the same batches either way (dagger.supervised_batch)
        supervised = D.buffer_from_arrays(arrays, dcfg.frame_dtype) if on_device else arrays
        log(f"stored expert data: {n} episodes x {arrays.t_max} steps, {int(arrays.valid.sum())} valid; "
            f"{gib:.2f} GiB preprocessed ({dcfg.frame_dtype}): "
            + ("held on the device" if on_device else
               f"over --supervised-device-gib {args.supervised_device_gib:g}, preprocessed per batch from the host"))
    run_config = {
        "vocab": loop.vocab_fingerprint(tok),
        "train": {"data_dir": os.path.abspath(args.data), "episodes": n, "init": args.init or None,
                  "init_params_sha256": init_sha, "t_max": args.t_max,
                  "train_house_seeds": sorted({int(e.fields["house_seed"]) for e in eps}),
                  "policy": policy_name, "policy_sha256": policy_sha, "long_horizon": lh,
                  "dataset_hash": ds.manifest.dataset_hash()},
    }
    return dict(dcfg=dcfg, ncfg=ncfg, ocfg=ocfg, env=env, pool=tables, pick=pick, ecfg=dset.expert,
                supervised=supervised, params=params, run_config=run_config, vocab=ds.vocab_path)


def main(argv: list[str] | None = None) -> int:
    args, names = parse(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")  # physics and policy in fp32
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    from vln_jax.config import ConfigError

    try:  # the flags first: bad values are named before anything is read or built
        dcfg = dagger_config(args, names)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from vln_jax.data.shards import DatasetError
    from vln_jax.eval.episodes import EvalError
    from vln_jax.locomotion.policy import PolicyFileError
    from vln_jax.train import dagger as D
    from vln_jax.train.checkpoint import CheckpointError
    from vln_jax.train.interrupt import TrainingStopped

    try:
        kw = build(args, dcfg)
    except (ConfigError, DatasetError, EvalError, CheckpointError, PolicyFileError, ValueError,
            FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:  # the vocab is copied into --out once the resume check passed
        res = D.train(out_dir=args.out, progress=not args.no_progress, **kw)
    except CheckpointError as e:  # another config than the checkpoint's, or a corrupt checkpoint
        print(f"error: {e}", file=sys.stderr)
        return 2
    except TrainingStopped as e:
        print(e)
        return e.exit_code
    last = res["history"][-1]
    line = f"loss {last['loss']:.4f} after {last['updates']} updates"
    on = [r for r in res["history"] if "agreement" in r]
    if on:
        line += f"; last rollout: beta {on[-1]['beta']:.3f} agreement {on[-1]['agreement']:.3f} " \
                f"success {on[-1]['success']:.3f}"
    print(f"{kw['dcfg'].schedule}: {line} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
