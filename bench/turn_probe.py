"""CPU probe of a locomotion policy: mean yaw rate and forward speed per navigation command.

    python -m bench.turn_probe POLICY.npz [--seconds 4] [--envs 4]

Flat floor, noise and pushes off (bench.locomotion's eval config); prints one line per command of
the navigator's table (forward, turn left, turn right, stand) and the fraction that fell.
"""

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from bench import locomotion as L
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P


def _yaw(q: np.ndarray) -> np.ndarray:
    return np.asarray(L.trunk_yaw(q), np.float64)  # [N]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--envs", type=int, default=4, help="envs per command")
    a = ap.parse_args(argv)
    params, meta = P.load_policy(a.policy, obs_size=E.OBS_SIZE)
    cfg = L.eval_config(L.env_config_from_meta(meta), "flat", 0)
    env = L.flat_env(cfg)
    table = L.command_table(cfg)  # [4, 3]
    modes = jnp.repeat(jnp.arange(4, dtype=jnp.int32), a.envs)  # [4 * envs]
    carry, batch = L.make_reset(env)(jax.random.PRNGKey(0), modes)
    steps = int(round(a.seconds / cfg.ctrl_dt))
    end = L.make_rollout(env)(params, carry, batch, n_steps=steps)
    q0, q1 = np.asarray(carry.data.qpos, np.float64), np.asarray(end.data.qpos, np.float64)
    fell = np.asarray(end.fell)
    turned = np.angle(np.exp(1j * (_yaw(q1) - _yaw(q0))))  # [4 * envs] rad
    yaw0 = _yaw(q0)
    fwd = np.sum((q1[:, :2] - q0[:, :2]) * np.stack([np.cos(yaw0), np.sin(yaw0)], -1), -1)
    print(f"{a.policy}: env_steps={meta.get('env_steps')}, {a.seconds} s, {a.envs} envs per command")
    for m, name in enumerate(("forward", "turn_left", "turn_right", "stand")):
        sl = slice(m * a.envs, (m + 1) * a.envs)
        print(f"  {name:10s} cmd={table[m].round(2)}  yaw rate {turned[sl].mean() / a.seconds:+.3f} rad/s"
              f"  forward {fwd[sl].mean() / a.seconds:+.3f} m/s  fell {fell[sl].mean():.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
