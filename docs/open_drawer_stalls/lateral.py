# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, json, numpy as np
import os; sys.path.insert(0, os.path.dirname(os.path.abspath(__file__))); sys.path.insert(0, '/work/main')
from analyze import replay
from rollouts.datasets import open_demos
from rollouts.env import TabletopEnv
env = TabletopEnv("open_drawer", render_images=False)
def lat_at(rel, z):
    idx = np.where((rel[:, 2] < z) & (np.hypot(rel[:, 0], rel[:, 1]) < 40))[0]
    return np.hypot(*rel[idx[0], :2]) if len(idx) else np.nan
def fmt(v):
    v = np.array(v, float); v = v[~np.isnan(v)]
    return f"median {np.median(v):4.1f} [{v.min():4.1f}, {v.max():4.1f}] mm, >6 mm: {int((v > 6).sum())}/{len(v)}"
for style in sys.argv[1:]:
    D40, D5 = [], []
    with open_demos(f"/tmp/demos/open_drawer_{style if style != 'default' else 'default'}.hdf5") as f:
        for demo in f:
            rel = []
            for row in demo.states:
                env.set_sim_state(row); rel.append(env.eef_pos() - env.site_pos("handle_site"))
            rel = np.array(rel) * 1000; D40.append(lat_at(rel, 40)); D5.append(lat_at(rel, 5))
    print(f"{style:8s} expert demos     lateral error at 40 mm above: {fmt(D40)} | at handle height (+5 mm): {fmt(D5)}")
    for ok in (True, False):
        P40, P5 = [], []
        for line in open(f"/tmp/od/{style}/episodes.jsonl"):
            rec = json.loads(line)
            if rec["success"] != ok: continue
            r = replay(rec); rel = (r["eef"] - r["handle"]) * 1000
            P40.append(lat_at(rel, 40)); P5.append(lat_at(rel, 5))
        if P40: print(f"{style:8s} policy {'success' if ok else 'failure'} ({len(P40):2d}) lateral error at 40 mm above: {fmt(P40)} | at handle height (+5 mm): {fmt(P5)}")
