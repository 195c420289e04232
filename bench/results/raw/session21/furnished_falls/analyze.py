import sys, numpy as np, mujoco
from collections import Counter
from vln_jax.world import robot, physics
from vln_jax.config import PhysicsConfig
from bench import locomotion as L
f = sys.argv[1]
r = np.load(f)
sd_tab = np.load(sys.argv[2] if len(sys.argv) > 2 else '/tmp/falls/start_sd.npy')
S = np.load(sys.argv[3] if len(sys.argv) > 3 else '/tmp/falls/houses8.npz')['starts']
modes, hidx, sidx = r['modes'], r['hidx'], r['sidx']
qpos, tilt, cg, cd, pidx = r['qpos'], r['tilt'], r['cg'], r['cd'], r['pidx']
bc, bh, bm = r['box_c'], r['box_h'], r['box_m']
T, B = tilt.shape
w = physics.make_world(PhysicsConfig()); m = w.mj_model; dd = mujoco.MjData(m)
proxy = set(int(i) for i in w.proxy_ids)
floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, 'floor')
gname = lambda g: m.geom(int(g)).name
names = list(robot.BODY_GEOMS) + list(robot.FOOT_GEOMS)
gids = np.array([m.geom(n).id for n in names]); R = m.geom_size[gids, 0]
cos60 = np.cos(np.deg2rad(60))
fall_t = np.where(((qpos[..., 2] < 0.15) | (tilt < cos60)).any(0), ((qpos[..., 2] < 0.15) | (tilt < cos60)).argmax(0), -1)
sdmap = {(int(a), int(b)): (c, d) for a, b, c, d in sd_tab}
def sdf_box(p, c, h):
    q = np.abs(p - c) - h
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
def spheres(q):
    dd.qpos[:] = q; mujoco.mj_kinematics(m, dd); return dd.geom_xpos[gids].copy()
start_pen = np.array([sdmap[(hidx[b], sidx[b])][0] for b in range(B)])
# house contact per step: robot geom vs proxy, dist < 0
def house_contacts(t, b):
    out = []
    for (g1, g2), dist in zip(cg[t, b], cd[t, b]):
        if dist < 0 and (g1 in proxy or g2 in proxy):
            pg, rg = (g1, g2) if g1 in proxy else (g2, g1)
            slot = int(pg) - min(proxy)
            out.append((gname(rg), int(pidx[t, b, slot]), float(dist)))
    return out
touch = np.zeros((T, B), bool)
for t in range(T):
    gg = cg[t]; isprox = np.isin(gg, list(proxy)).any(-1)
    touch[t] = (isprox & (cd[t] < 0)).any(-1)
first_touch = np.where(touch.any(0), touch.argmax(0), -1)
npen = (cd < 0).sum(-1)
print('max penetrating contacts in a step', npen.max(), 'of', cd.shape[-1], 'steps with all slots penetrating', (npen >= cd.shape[-1]).sum())
print('envs touching house at step 0:', touch[0].sum(), ' start penetrating statically:', (start_pen < 0).sum(), '/', B)
for mo in np.unique(modes):
    sel = modes == mo
    print(L.MODES[mo], 'falls', (fall_t[sel] >= 0).sum(), '/', sel.sum(), ' of them start-penetrating:', ((fall_t >= 0) & sel & (start_pen < 0)).sum(),
          ' falls among start-penetrating', ((fall_t >= 0) & sel & (start_pen < 0)).sum(), '/', (sel & (start_pen < 0)).sum(),
          ' among clear starts', ((fall_t >= 0) & sel & (start_pen >= 0)).sum(), '/', (sel & (start_pen >= 0)).sum())
# dropped contacts: a sphere penetrating a house box that is not among the 4 proxies
def dropped(b, ts):
    res = []
    M = bm[b]
    for t in ts:
        p = spheres(qpos[t, b])
        sd = sdf_box(p[:, None], bc[b][None], bh[b][None]) - R[:, None]
        sd[:, ~M] = np.inf
        pen = np.argwhere(sd < -0.002)
        prox = set(int(i) for i in pidx[t, b] if i >= 0)
        for gi, bi in pen:
            if bi not in prox:
                res.append((t, names[gi], int(bi), float(sd[gi, bi])))
    return res
print('\n=== fallen envs')
rows = []
for b in np.where(fall_t >= 0)[0]:
    tf = fall_t[b]
    z = qpos[:, b, 2]; ti = np.degrees(np.arccos(np.clip(tilt[:, b], -1, 1)))
    hc = house_contacts(max(tf - 1, 0), b)
    win = [house_contacts(t, b) for t in range(max(0, tf - 50), tf + 1)]
    geoms = Counter(g for wc in win for g, _, _ in wc)
    boxes = Counter(bi for wc in win for _, bi, _ in wc)
    bx = {bi: (bc[b][bi].round(2).tolist(), bh[b][bi].round(2).tolist()) for bi in boxes}
    # box under trunk at the fall: top below trunk
    xy = qpos[tf, b, :2]
    inside = np.all(np.abs(xy - bc[b][:, :2]) <= bh[b][:, :2], -1) & bm[b]
    under = [(int(i), round(float(bc[b][i, 2] + bh[b][i, 2]), 3)) for i in np.where(inside)[0]]
    drp = dropped(b, range(max(0, tf - 50), tf + 1))
    d0 = dropped(b, [0])
    print(f'env {b} {L.MODES[modes[b]]} house {hidx[b]} start {sidx[b]} pose {np.round(S[hidx[b], sidx[b]], 2).tolist()} fall t={tf*0.02:.2f}s '
          f'start_pen {start_pen[b]:.3f} gap_trunk {sdmap[(hidx[b], sidx[b])][1]:.2f} first_touch t={first_touch[b]*0.02:.2f}s touching@0 {touch[0,b]}')
    print(f'   z: t0 {z[0]:.3f} min-before-fall {z[:max(tf,1)].min():.3f} at fall {z[tf]:.3f}; tilt deg at 0.5s-before {ti[max(tf-25,0)]:.0f} 0.2s-before {ti[max(tf-10,0)]:.0f} fall {ti[tf]:.0f}; touch frac last 1s {touch[max(0,tf-50):tf+1,b].mean():.2f}')
    print(f'   contacts in last 1 s: {dict(geoms)}  boxes {bx}  box under trunk {under}')
    print(f'   dropped (non-proxy penetration) last 1s: {len(drp)} {drp[:3]} ; at step0 {d0[:3]}')
    rows.append(dict(env=int(b), mode=L.MODES[modes[b]], t=float(tf * 0.02), start_pen=float(start_pen[b])))
np.save(f.replace('.npz', '_falls.npy'), rows, allow_pickle=True)
