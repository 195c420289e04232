import numpy as np, mujoco
from vln_jax.world import robot, physics
from vln_jax.config import PhysicsConfig
d = np.load(__import__('sys').argv[1])
C, Hh, M, S = d['center'], d['half'], d['mask'], d['starts']
w = physics.make_world(PhysicsConfig())
m = w.mj_model; dd = mujoco.MjData(m)
dd.qpos[:] = robot.HOME_QPOS; mujoco.mj_forward(m, dd)
names = list(robot.BODY_GEOMS) + list(robot.FOOT_GEOMS)
ids = [m.geom(n).id for n in names]
P = dd.geom_xpos[ids].copy(); P[:, :2] -= dd.qpos[:2]; R = m.geom_size[ids, 0]
print('sphere local xy extents', P[:, 0].min() - R.max(), P[:, 0].max() + R.max(), P[:, 1].min(), P[:, 1].max())
def sdf_box(p, c, h):  # p [...,3]
    q = np.abs(p - c) - h
    out = np.linalg.norm(np.maximum(q, 0), axis=-1)
    inn = np.minimum(q.max(-1), 0)
    return out + inn
res = []
for hh in range(S.shape[0]):
    for s in range(S.shape[1]):
        x, y, yaw = S[hh, s]
        c, sn = np.cos(yaw), np.sin(yaw)
        wp = np.stack([x + c * P[:, 0] - sn * P[:, 1], y + sn * P[:, 0] + c * P[:, 1], P[:, 2]], -1)  # [G,3]
        bc, bh = C[hh][M[hh]], Hh[hh][M[hh]]
        sd = sdf_box(wp[:, None], bc[None], bh[None]) - R[:, None]  # [G, NB]
        gap = np.maximum(np.abs(np.array([x, y]) - bc[:, :2]) - bh[:, :2], 0).__pow__(2).sum(-1) ** 0.5
        res.append((hh, s, sd.min(), names[np.unravel_index(sd.argmin(), sd.shape)[0]], gap.min()))
sd = np.array([r[2] for r in res]); gap = np.array([r[4] for r in res])
print('starts', len(res), 'penetrating (<0)', (sd < 0).sum(), '<5mm', (sd < 0.005).sum(), '<2cm', (sd < 0.02).sum(), '<5cm', (sd<0.05).sum())
print('trunk xy gap to nearest box: min', gap.min(), 'quantiles', np.quantile(gap, [0.01, 0.05, 0.5]))
pen = [r for r in res if r[2] < 0]
from collections import Counter
print(Counter(r[3] for r in pen))
print('worst', sorted(pen, key=lambda r: r[2])[:10])
np.save(__import__('sys').argv[2], np.array([(r[0], r[1], r[2], r[4]) for r in res]))
print('--- penetrated boxes')
for hh, s, v, g, _ in sorted(pen, key=lambda r: r[2])[:12]:
    x, y, yaw = S[hh, s]
    c, sn = np.cos(yaw), np.sin(yaw)
    wp = np.stack([x + c * P[:, 0] - sn * P[:, 1], y + sn * P[:, 0] + c * P[:, 1], P[:, 2]], -1)
    bc, bh = C[hh][M[hh]], Hh[hh][M[hh]]
    sdd = sdf_box(wp[:, None], bc[None], bh[None]) - R[:, None]
    gi, bi = np.unravel_index(sdd.argmin(), sdd.shape)
    print(hh, s, round(v,3), names[gi], 'sphere z', round(wp[gi,2],3), 'box c', bc[bi].round(2), 'half', bh[bi].round(2))
# how many penetrations per box kind: wall-like (one half < 0.1, height > 1)
