"""Does a long-horizon navigator tell "stop here" from "I just stopped"? Teacher forcing on a
native dataset, at every expert Stop that is not an episode's last step: P(Stop) at the Stop, at
the step after it with the true previous action (Stop; the robot stood still, so the frame is
the Stop's own), and at that step with the previous action replaced by the one before the Stop.
A navigator without ``prev_action`` is probed at the Stop and the step after only.

    python tools/probe_stop_after_stop.py CKPT DATA [--out FILE.json]

Session 43 (NOTES.md): a 0.02-scale ``prev_action`` table gave 0.64 after a Stop (0.66 with it
replaced): the navigator had not learned to use it; at unit scale 0.13 (0.78 replaced)."""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vln_jax.model import navigator  # noqa: E402
from vln_jax.train import loop  # noqa: E402
from vln_jax.train import shard_data as SD  # noqa: E402

STOP = 3  # navigator index of Stop (4-action navigators)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("data")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = loop.checkpoint_navigator_config(args.ckpt)
    if cfg.num_actions != 4:
        print(f"error: {args.ckpt}: a {cfg.num_actions}-action navigator has no Stop", file=sys.stderr)
        return 2
    params, tok = loop.load_navigator(args.ckpt)
    arr = SD.encode_native(SD.load_native(args.data), tok, cfg.vision, cfg.language.max_len, cfg.num_actions,
                           frames="memory")

    @jax.jit
    def probs(p, ids, mask, rgb, depth, prev):  # noqa: ANN001, ANN202
        return jax.nn.softmax(navigator.apply(p, ids, mask, rgb, depth, cfg, prev_actions=prev).logits)  # [T, A]

    at, after, replaced = [], [], []
    for i in range(len(arr)):
        b = arr.batch(np.array([i]))
        a, n = np.asarray(b["actions"][0]), int(np.asarray(b["valid"][0]).sum())
        stops = [t for t in range(n - 1) if a[t] == STOP]
        if not stops:
            continue
        prev = np.asarray(navigator.previous_actions(jnp.asarray(a), cfg.num_actions)) if cfg.prev_action else None
        inputs = (b["ids"][0], b["lang_mask"][0], b["rgb"][0], b["depth"][0])
        p = np.asarray(probs(params, *inputs, None if prev is None else jnp.asarray(prev)))
        for t in stops:
            at.append(p[t, STOP])
            after.append(p[t + 1, STOP])
            if prev is not None:
                alt = prev.copy()
                alt[t + 1] = prev[t]  # as if the Stop had not been taken
                replaced.append(np.asarray(probs(params, *inputs, jnp.asarray(alt)))[t + 1, STOP])
    out = {"checkpoint": args.ckpt, "data": args.data, "prev_action": cfg.prev_action, "stops": len(at),
           "p_stop_at_expert_stop": float(np.mean(at)), "p_stop_after": float(np.mean(after)),
           "p_stop_after_above_half": float(np.mean(np.asarray(after) > 0.5)),
           "p_stop_after_prev_replaced": float(np.mean(replaced)) if replaced else None}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
