# Diagnosis script for docs/open_drawer_stalls.md, section 7: where failed open_drawer episodes end.
# Usage: .venv/bin/python docs/open_drawer_stalls/failure_modes.py RUN/episodes.jsonl ...
"""Classify each failed episode by its last end-effector position relative to the handle (no rendering)."""
import json, sys, numpy as np
from rollouts.env import TabletopEnv
for path in sys.argv[1:]:
    recs = [json.loads(l) for l in open(path)]
    env = TabletopEnv("open_drawer", recs[0]["style"] or "", render_images=False)
    modes = {"finger on bar (z +30..+40 mm)": 0, "palm on bar (z -35..-20 mm)": 0, "other": 0}
    xs = []
    for r in recs:
        if r["success"]: continue
        env.reset(seed=r["seed"]); h = env.site_pos("handle_site").copy()
        rel = (np.array(r["eef_positions"][-1]) - h) * 1000
        if 30 <= rel[2] <= 40: modes["finger on bar (z +30..+40 mm)"] += 1; xs.append(rel[0])
        elif -35 <= rel[2] <= -20: modes["palm on bar (z -35..-20 mm)"] += 1
        else: modes["other"] += 1
    print(path.split("/")[-2], sum(not r["success"] for r in recs), "failures:", modes, "finger-on-bar x offset median %.1f mm" % np.median(xs) if xs else "")
