import numpy as np
r = np.load("/tmp/diag/fwd.npz"); vx, bl = r["vx"], r["blocked"]  # [T, B]
T, B = vx.shape
fell = np.maximum.accumulate((r["z"] < 0.15) | (r["up"] < np.cos(np.deg2rad(60))), 0)
warm = np.arange(T)[:, None] >= 50
counted = warm & ~fell
ok = counted & ~bl
err = lambda m: abs(vx[m].mean() - 0.6) / 0.6 if m.any() else float("nan")
print(f"blocked_frac {(counted & bl).sum() / counted.sum():.3f}  counted ok {ok.sum()}  tracking_err {err(ok):.3f}  mean vx {vx[ok].mean():.3f}")
# steps since the env last touched the house
since = np.full((T, B), 10**6)
last = np.full(B, -10**6)
for t in range(T):
    last = np.where(bl[t], t, last); since[t] = t - last
first = np.where(bl.any(0), bl.argmax(0), T)  # first contact step per env
before_first = np.arange(T)[:, None] < first[None]
for name, m in [("before first contact", ok & before_first), ("after first contact", ok & ~before_first),
                ("<=5 steps after a contact", ok & (since <= 5)), ("6-25 after", ok & (since > 5) & (since <= 25)),
                (">25 after or never", ok & (since > 25)),
                ("wall <0.3 m ahead", ok & r["a03"]), ("wall 0.3-0.8 m", ok & ~r["a03"] & r["a08"]), ("no wall within 0.8", ok & ~r["a08"])]:
    print(f"{name:28s} steps {m.sum():6d} ({m.sum()/max(ok.sum(),1):.2f})  mean vx {vx[m].mean() if m.any() else float('nan'):.3f}  err {err(m):.3f}")
print("envs ever in contact", bl.any(0).sum(), "of", B, "; first contact step median", np.median(first))
