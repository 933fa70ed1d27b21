# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
"""Per style: which pre-grasp states the demos contain (kept frames only), relative to the handle."""
import sys, json, numpy as np
sys.path.insert(0, '/work/main')
from rollouts.datasets import open_demos
from rollouts.env import TabletopEnv
from interp.models.train import noop_mask
d = sys.argv[1]
env = TabletopEnv("open_drawer", render_images=False)
out = {}
for style in ("default", "quickly", "slowly"):
    R, A, K, G = [], [], [], []
    cross = []; lastpre=[]; atclose=[]; nlow=[]
    with open_demos(f"{d}/open_drawer_{style}.hdf5") as f:
        for demo in f:
            a = demo.actions; keep = noop_mask(a) & ~demo.perturbed
            rel = []
            for row in demo.states:
                env.set_sim_state(row); rel.append(env.eef_pos() - env.site_pos("handle_site"))
            rel = np.array(rel) * 1000
            cl = np.where(a[:, 6] > 0.5)[0]; c = cl[0] if len(cl) else len(a)
            pre = np.zeros(len(a), bool); pre[:c] = True
            R.append(rel); A.append(a); K.append(keep & pre); G.append(np.r_[np.ones(c), np.zeros(len(a)-c)].astype(bool))
            # xy error when z first comes within 10 mm of the handle height (descending)
            zc = np.where((rel[:c+1, 2] < 10) & (np.abs(rel[:c+1, 0]) < 30) & (np.abs(rel[:c+1, 1]) < 30))[0]
            if len(zc): cross.append(np.hypot(*rel[zc[0], :2]))
            if c < len(a) and c > 0: lastpre.append(np.linalg.norm(rel[c-1])); atclose.append(np.linalg.norm(rel[c])); nlow.append(int(((rel[:c,2]<20)&(np.hypot(rel[:c,0],rel[:c,1])<30)&keep[:c]).sum()))
    R, A, K = np.concatenate(R), np.concatenate(A), np.concatenate(K)
    r = R[K]; a = A[K]
    near = np.linalg.norm(r, axis=1) < 10
    xy = np.hypot(r[:, 0], r[:, 1])
    below = (r[:, 2] < -10) & (xy < 20)
    at_height = (np.abs(r[:, 2]) < 5)
    ring = at_height & (xy >= 6) & (xy < 15)
    print(f"{style:8s} kept pre-grasp frames {K.sum():5d} | within 10 mm of handle {near.sum():4d} | "
          f"at handle height (|dz|<5mm) with xy 6-15 mm off {ring.sum():3d} | below handle (dz<-10, xy<20) {below.sum():3d} | "
          f"xy err at first dz<10mm: median {np.median(cross):.1f} max {np.max(cross):.1f} mm | dist at last pre-close frame median {np.median(lastpre):.1f} mm, at close {np.median(atclose):.1f} mm | kept frames per demo with dz<20mm,xy<30mm before close: mean {np.mean(nlow):.1f}")
    if ring.sum():
        print("    ring frames: mean action", a[ring][:, [0,1,2,6]].mean(0).round(3), " |a_z|", np.abs(a[ring][:,2]).mean().round(3))

print("push frames near the handle (dz<30mm, xy<30mm) and after-push recovery frames kept there, per style:")
for style in ("default", "quickly", "slowly"):
    near_push = 0; bursts = 0; near_bursts = 0
    with open_demos(f"{d}/open_drawer_{style}.hdf5") as f:
        for demo in f:
            p = demo.perturbed
            rel = []
            for row in demo.states:
                env.set_sim_state(row); rel.append(env.eef_pos() - env.site_pos("handle_site"))
            rel = np.array(rel) * 1000
            nb = (rel[:, 2] < 30) & (np.hypot(rel[:, 0], rel[:, 1]) < 30)
            starts = np.where(p & ~np.r_[False, p[:-1]])[0]
            bursts += len(starts); near_bursts += int(nb[starts].sum()); near_push += int((p & nb).sum())
    print(f"  {style:8s} push bursts {bursts}, starting within 30 mm of handle (dz<30): {near_bursts}; pushed frames there {near_push}")
