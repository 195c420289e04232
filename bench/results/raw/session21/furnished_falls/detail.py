import sys, numpy as np
r = np.load(sys.argv[1]); envs = [int(x) for x in sys.argv[2].split(',')]
q, tilt, qv, cd, cg = r['qpos'], r['tilt'], r['qvel'], r['cd'], r['cg']
import mujoco
from vln_jax.world import physics
w = physics.make_world(); m = w.mj_model; prox = set(w.proxy_ids.tolist())
for b in envs:
    ti = np.degrees(np.arccos(np.clip(tilt[:, b], -1, 1)))
    print(f'env {b}: t(s)  z  tilt  |v_xy| wx wy wz  house-pen-depth(min) geoms')
    for t in list(range(0, 60, 3)) + list(range(60, 200, 20)) + [400, 999]:
        hp = [(m.geom(int(g2 if g1 in prox else g1)).name, round(float(d), 3)) for (g1, g2), d in zip(cg[t, b], cd[t, b]) if d < 0 and (g1 in prox or g2 in prox)]
        print(f'  {t*0.02:5.2f} {q[t,b,2]:.3f} {ti[t]:5.1f} {np.hypot(*qv[t,b,:2]):.2f} {qv[t,b,3]:6.2f} {qv[t,b,4]:6.2f} {qv[t,b,5]:6.2f} {hp}')
