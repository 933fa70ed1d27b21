# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
"""For every episode of a run: the frames where the policy's gripper is at handle height (|dz| < 6 mm,
lateral < 15 mm, before any grasp); the max P(gripper > 0.5) over those frames under each instruction."""
import sys, json, numpy as np
sys.argv_saved = sys.argv; sys.argv = [sys.argv[0], "/dev/null", "all"]
import os; sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
exec(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'probe.py')).read().split("path, which =")[0])
sys.argv = sys.argv_saved
for path in sys.argv[1:]:
    tab = {s: [] for s in ("default", "quickly", "slowly")}; n_frames = []
    for line in open(path):
        rec = json.loads(line)
        env = TabletopEnv(rec["task"], rec["style"] or "", image_size=64, max_steps=400)
        obs, _ = env.reset(seed=rec["seed"]); frames = []
        for t, a in enumerate(rec["actions"]):
            rel = (env.eef_pos() - env.site_pos("handle_site")) * 1000
            if abs(rel[2]) < 6 and np.hypot(rel[0], rel[1]) < 15: frames.append(obs)
            if a[6] > 0.5 or (rel[2] < -20 and np.hypot(rel[0], rel[1]) < 40): break
            obs, *_ = env.step(np.asarray(a))
        env.close(); n_frames.append(len(frames))
        if not frames:
            for s in tab: tab[s].append(np.nan)
            continue
        res = probe(frames)
        for s in tab: tab[s].append(float(res[s][1].max()))
    print(f"{path}: episodes with a handle-height frame: {sum(n > 0 for n in n_frames)}/{len(n_frames)} (frames each: {n_frames})")
    for s, v in tab.items():
        v = np.array(v); v = v[~np.isnan(v)]
        print(f"   instruction {s:8s}: would close (max P > 0.5) in {int((v > 0.5).sum())}/{len(v)}; mean max-P {v.mean():.2f}")
