"""Per-step diagnosis of the furnished 'forward' row: where does the tracking error of the
unblocked steps come from?"""
import dataclasses, sys, time
sys.path.insert(0, "/work/main")
import jax, jax.numpy as jnp, numpy as np
from bench import locomotion as L
from vln_jax.locomotion import env as E, policy as P
from vln_jax.world import physics

params, meta = P.load_policy("data/policies/go2_joystick/policy.npz", obs_size=E.OBS_SIZE)
base = L.env_config_from_meta(meta)
envs = L.build_envs(base, ["furnished"], int(sys.argv[2]) if len(sys.argv) > 2 else 4)
env = envs["furnished"]
B = int(sys.argv[1]) if len(sys.argv) > 1 else 64
reset = L.make_reset(env)
carry, batch = reset(jax.random.PRNGKey(0), jnp.zeros(B, jnp.int32))
cfg, world = env.cfg, env.world
home = jnp.asarray(L.robot.HOME_CTRL, jnp.float32)
lo = jnp.asarray(world.mj_model.actuator_ctrlrange[:, 0], jnp.float32)
hi = jnp.asarray(world.mj_model.actuator_ctrlrange[:, 1], jnp.float32)
proxy_ids = jnp.asarray(world.proxy_ids, jnp.int32)
cmd = jnp.asarray([0.6, 0.0, 0.0], jnp.float32)

def touches(data):
    geom = data.contact.geom
    proxy = jnp.any(geom[:, :, None] == proxy_ids, axis=(1, 2))
    return jnp.any(proxy & (data.contact.dist < 0.0))

def one(data, last, dom, boxes):
    act = P.policy(params, E.policy_observation(data, last, cmd))
    ctrl = jnp.clip(home + cfg.action_scale * act, lo, hi)
    w = world._replace(model=env.model_for(dom))
    return physics.control_step(w, data, ctrl, boxes), act

@jax.jit
def run(data, last, dom, boxes):
    def body(c, _):
        d, a = c
        d, a = jax.vmap(one)(d, a, dom, boxes)
        gyro, grav, linvel = jax.vmap(E._body_frame)(d)
        ahead = {r: jax.vmap(L.obstacle_ahead, in_axes=(0, 0, 0, None))(d.qpos[:, :2], L.trunk_yaw(d.qpos), boxes, r)
                 for r in (0.3, 0.5, 0.8)}
        rec = dict(vx=linvel[:, 0], blocked=jax.vmap(touches)(d), z=d.qpos[:, 2], up=-grav[:, 2],
                   a03=ahead[0.3], a05=ahead[0.5], a08=ahead[0.8])
        return (d, a), rec
    _, recs = jax.lax.scan(body, (data, last), None, length=1000)
    return recs

t0 = time.time()
r = jax.device_get(run(carry.data, carry.last_act, batch.dom, batch.boxes))
print(f"rollout {time.time()-t0:.0f} s")
np.savez("/tmp/diag/fwd.npz", **r)
