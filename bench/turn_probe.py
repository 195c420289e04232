"""Probe of locomotion policies: mean yaw rate and forward speed per navigation command.

    python -m bench.turn_probe POLICY.npz [POLICY.npz ...] [--seconds 4] [--envs 4] [--json OUT]

Flat floor, noise and pushes off (bench.locomotion's eval config); prints one line per command of
the navigator's table (forward, turn left, turn right, stand) and the fraction that fell, then
each policy's worst tracking error over forward and the two turns. Several files (e.g. the
``snapshots/`` a training run writes at every eval) share one compiled rollout, so the probe
picks a run's best snapshot by a validation measure of its own (seed 0 starts on flat floor; the
quality benchmark draws its own starts, houses and randomisation). ~45 s per file on the
2-core CPU at the defaults.
"""

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from bench import locomotion as L
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P

COMMANDS = ("forward", "turn_left", "turn_right", "stand")


def _yaw(q: np.ndarray) -> np.ndarray:
    return np.asarray(L.trunk_yaw(q), np.float64)  # [N]


def summarize(turned: np.ndarray, fwd: np.ndarray, fell: np.ndarray, table: np.ndarray,
              envs: int, seconds: float) -> dict:
    """Per command (``COMMANDS``; ``envs`` consecutive envs each): mean yaw rate, forward speed,
    fall fraction and the tracking error |rate - cmd| / |cmd| (forward: body x speed; turns: yaw
    rate); ``worst_err``: the largest of forward / turn left / turn right.
    turned [4 * envs] rad, fwd [4 * envs] m, fell [4 * envs] bool, table [4, 3]."""
    out: dict = {}
    for m, name in enumerate(COMMANDS):
        sl = slice(m * envs, (m + 1) * envs)
        row = {"yaw_rate": float(turned[sl].mean() / seconds), "forward": float(fwd[sl].mean() / seconds),
               "fell": float(fell[sl].mean())}
        if name == "forward":
            row["err"] = abs(row["forward"] - float(table[m, 0])) / abs(float(table[m, 0]))
        elif name != "stand":
            row["err"] = abs(row["yaw_rate"] - float(table[m, 2])) / abs(float(table[m, 2]))
        out[name] = row
    out["worst_err"] = max(out[n]["err"] for n in COMMANDS[:3])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", nargs="+")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--envs", type=int, default=4, help="envs per command")
    ap.add_argument("--json", default=None, help="write every policy's numbers here")
    a = ap.parse_args(argv)
    results = {}
    rollout = None  # (env config, jitted reset, jitted rollout): rebuilt only if a file's differs
    modes = jnp.repeat(jnp.arange(4, dtype=jnp.int32), a.envs)  # [4 * envs]
    for path in a.policy:
        params, meta = P.load_policy(path, obs_size=E.OBS_SIZE)
        cfg = L.eval_config(L.env_config_from_meta(meta), "flat", 0)
        if rollout is None or cfg != rollout[0]:
            env = L.flat_env(cfg)
            rollout = (cfg, L.make_reset(env), L.make_rollout(env))
        _, reset, run = rollout
        table = L.command_table(cfg)  # [4, 3]
        carry, batch = reset(jax.random.PRNGKey(0), modes)
        steps = int(round(a.seconds / cfg.ctrl_dt))
        end = run(params, carry, batch, n_steps=steps)
        q0, q1 = np.asarray(carry.data.qpos, np.float64), np.asarray(end.data.qpos, np.float64)
        turned = np.angle(np.exp(1j * (_yaw(q1) - _yaw(q0))))  # [4 * envs] rad
        yaw0 = _yaw(q0)
        fwd = np.sum((q1[:, :2] - q0[:, :2]) * np.stack([np.cos(yaw0), np.sin(yaw0)], -1), -1)
        res = summarize(turned, fwd, np.asarray(end.fell), table, a.envs, a.seconds)
        res.update(env_steps=meta.get("env_steps"), symmetry=params.symmetry)
        results[path] = res
        print(f"{path}: env_steps={meta.get('env_steps')}, {a.seconds} s, {a.envs} envs per command")
        for m, name in enumerate(COMMANDS):
            r = res[name]
            print(f"  {name:10s} cmd={table[m].round(2)}  yaw rate {r['yaw_rate']:+.3f} rad/s"
                  f"  forward {r['forward']:+.3f} m/s  fell {r['fell']:.0%}")
        print(f"  worst tracking error (forward, turns): {res['worst_err']:.1%}")
    if len(results) > 1:
        best = min(results, key=lambda k: results[k]["worst_err"])
        print(f"best: {best} (worst error {results[best]['worst_err']:.1%})")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"seconds": a.seconds, "envs": a.envs, "policies": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
