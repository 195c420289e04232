"""Record furnished-house rollouts of the shipped policy (as bench.locomotion's quality part)."""
import argparse, dataclasses, time, os
import jax, jax.numpy as jnp, numpy as np
from bench import locomotion as L
from vln_jax.locomotion import env as E, policy as P
from vln_jax.world import physics, robot

ap = argparse.ArgumentParser()
ap.add_argument('--modes', default='forward,turn_left')
ap.add_argument('--envs', type=int, default=128, help='per mode')
ap.add_argument('--seconds', type=float, default=20.0)
ap.add_argument('--seed', type=int, default=0)
ap.add_argument('--houses', type=int, default=8)
ap.add_argument('--chunk', type=int, default=100)
ap.add_argument('--out', default='/tmp/falls/run0.npz')
ap.add_argument('--open_floor', type=int, default=-1, help='(fix test) override nothing; placeholder')
a = ap.parse_args()
jax.config.update('jax_default_matmul_precision', 'highest')
params, meta = P.load_policy(L.DEFAULT_POLICY, obs_size=E.OBS_SIZE)
base = L.env_config_from_meta(meta)
envs = L.build_envs(base, ['furnished'], a.houses)
env = envs['furnished']
houses = env._houses
starts = env._starts
modes = np.concatenate([np.full(a.envs, L.MODES.index(m), np.int32) for m in a.modes.split(',')])
B = len(modes)
reset = L.make_reset(env)
carry, batch = reset(jax.random.PRNGKey(a.seed), jnp.asarray(modes))
# identify house and start index
q0 = np.asarray(carry.data.qpos)
bc = np.asarray(batch.boxes.center)
hidx = np.array([int(np.argmin([np.abs(bc[b] - np.asarray(houses.center[h])).sum() for h in range(starts.shape[0])])) for b in range(B)])
sidx = np.array([int(np.argmin(np.linalg.norm(starts[hidx[b], :, :2] - q0[b, :2], axis=-1))) for b in range(B)])

cfg = env.cfg; world = env.world
table = jnp.asarray(L.command_table(cfg))
home = jnp.asarray(robot.HOME_CTRL, jnp.float32)
lo = jnp.asarray(world.mj_model.actuator_ctrlrange[:, 0]); hi = jnp.asarray(world.mj_model.actuator_ctrlrange[:, 1])
scale = float(cfg.action_scale)
switch_steps = max(1, int(round(cfg.command.switch_s / cfg.ctrl_dt)))

def prox_idx(boxes, xy):
    gap = jnp.maximum(jnp.abs(xy - boxes.center[:, :2]) - boxes.half[:, :2], 0.0)
    dist = jnp.where(boxes.mask, jnp.linalg.norm(gap, axis=-1), jnp.inf)
    neg, idx = jax.lax.top_k(-dist, world.cfg.n_proxies)
    return jnp.where(-neg < physics.PROXY_CULL, idx, -1)

def one_env(data, last_act, cmd, dom, boxes):
    act = P.policy(params, E.policy_observation(data, last_act, cmd))
    ctrl = jnp.clip(home + scale * act, lo, hi)
    w = world._replace(model=env.model_for(dom))
    pidx = prox_idx(boxes, data.qpos[:2])
    data = physics.control_step(w, data, ctrl, boxes)
    return data, act, pidx

@jax.jit
def run(carry, batch):
    def body(c, _):
        key, k_sw = jax.random.split(c.key)
        new_idx = jax.random.randint(k_sw, c.cmd_idx.shape, 0, 3)
        switch_now = batch.switching & (c.t % switch_steps == 0)
        idx = jnp.where(switch_now, new_idx, c.cmd_idx)
        cmd = table[idx]
        data, act, pidx = jax.vmap(one_env)(c.data, c.last_act, cmd, batch.dom, batch.boxes)
        _, gravity, _ = jax.vmap(E._body_frame)(data)
        fell_env = jax.vmap(env._fell)(data)
        rec = dict(qpos=data.qpos, qvel=data.qvel[:, :6], tilt=-gravity[:, 2], fell_env=fell_env,
                   cg=data.contact.geom.astype(jnp.int16), cd=data.contact.dist, pidx=pidx.astype(jnp.int16), cmd=idx.astype(jnp.int8))
        return c._replace(data=data, last_act=act, cmd_idx=idx, t=c.t + 1, key=key), rec
    return jax.lax.scan(body, carry, None, length=a.chunk)

steps = int(round(a.seconds / cfg.ctrl_dt))
recs = []
t0 = time.time()
for i in range(steps // a.chunk):
    carry, rec = run(carry, batch)
    recs.append(jax.tree.map(np.asarray, rec))
    print(f'chunk {i} {time.time()-t0:.0f}s', flush=True)
rec = {k: np.concatenate([r[k] for r in recs], 0) for k in recs[0]}
np.savez_compressed(a.out, modes=modes, hidx=hidx, sidx=sidx, q0=q0, box_c=bc, box_h=np.asarray(batch.boxes.half), box_m=np.asarray(batch.boxes.mask), **rec)
tilt = rec['tilt']; z = rec['qpos'][..., 2]
fell = ((z < cfg.min_height) | (tilt < np.cos(np.deg2rad(cfg.max_tilt_deg)))).any(0)
for m in a.modes.split(','):
    sel = modes == L.MODES.index(m)
    print(m, 'falls', fell[sel].sum(), '/', sel.sum(), 'fell_env', rec['fell_env'].any(0)[sel].sum())
print('total', time.time() - t0)
