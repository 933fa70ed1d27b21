# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, json, numpy as np
sys.path.insert(0, '/work/main')
from rollouts.datasets import open_demos
from rollouts.env import TabletopEnv
from interp.models.train import noop_mask
d = sys.argv[1]
env = TabletopEnv("open_drawer", render_images=False)
res = {}
for style in ("default", "quickly", "slowly"):
    rows = []
    with open_demos(f"{d}/open_drawer_{style}.hdf5") as f:
        for demo in f:
            a = demo.actions; st = demo.states; pert = demo.perturbed
            keep = noop_mask(a) & ~pert
            eef, handle, drawer = [], [], []
            for row in st:
                env.set_sim_state(row); eef.append(env.eef_pos()); handle.append(env.site_pos("handle_site")); drawer.append(env.drawer_qpos())
            eef, handle, drawer = map(np.array, (eef, handle, drawer))
            rel = eef - handle
            g = a[:, 6]
            cl = np.where(g > 0.5)[0]; close = int(cl[0]) if len(cl) else len(a)
            opened = np.where(g < -0.5)[0]; rel_open = int(opened[0]) if len(opened) else len(a)
            sp = np.linalg.norm(a[:, :3], axis=1)
            # phases by gripper command: approach+lower (g==0) | grip+pull (g==1) | release+retreat (g==-1)
            rows.append(dict(seed=demo.seed, len=len(a), close=close, pull_steps=rel_open - close,
                             close_off=(rel[min(close,len(a)-1)] * 1000).round(1).tolist(),
                             kept_pre=int(keep[:close].sum()), kept_close=int(keep[close:rel_open].sum()),
                             kept_post=int(keep[rel_open:].sum()), dropped_still=int((~noop_mask(a)).sum()),
                             pushed=int(pert.sum()),
                             pre_speed_lt_0p1=int((sp[:close] < 0.1).sum()),
                             pre_speed_lt_0p05=int((sp[:close] < 0.05).sum()),
                             lower_speed_last5=sp[max(close-5,0):close].round(3).tolist(),
                             drawer_at_release=float(drawer[rel_open] if rel_open < len(drawer) else drawer[-1]),
                             success=demo.success, closed=bool(len(cl))))
    res[style] = rows
    L = np.array([r["len"] for r in rows]); C = np.array([r["close"] for r in rows]); P = np.array([r["pull_steps"] for r in rows])
    off = np.array([r["close_off"] for r in rows])
    print(f"{style:8s} len {L.mean():.1f} [{L.min()},{L.max()}]  steps-to-close {C.mean():.1f} [{C.min()},{C.max()}]  grip+pull steps {P.mean():.1f}  "
          f"close offset mm mean {off.mean(0).round(1)} sd {off.std(0).round(1)} |off| max {np.linalg.norm(off,axis=1).max():.1f}  "
          f"kept pre/close/post {sum(r['kept_pre'] for r in rows)}/{sum(r['kept_close'] for r in rows)}/{sum(r['kept_post'] for r in rows)} "
          f"dropped_still {sum(r['dropped_still'] for r in rows)} pushed {sum(r['pushed'] for r in rows)} "
          f"never-closed {sum(not r['closed'] for r in rows)} pre-close steps |a|<0.1: {sum(r['pre_speed_lt_0p1'] for r in rows)}  <0.05: {sum(r['pre_speed_lt_0p05'] for r in rows)}")
json.dump(res, open("/tmp/od/demo_phases.json", "w"), indent=0)
