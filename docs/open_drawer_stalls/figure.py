# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, json, numpy as np
import os; sys.path.insert(0, os.path.dirname(os.path.abspath(__file__))); sys.path.insert(0, '/work/main')
import matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
from analyze import replay
from rollouts.datasets import open_demos
from rollouts.env import TabletopEnv
env = TabletopEnv("open_drawer", render_images=False)
fig, axes = plt.subplots(1, 2, figsize=(8, 3.4), sharey=True)
for ax, style in zip(axes, ("quickly", "slowly")):
    with open_demos(f"/tmp/demos/open_drawer_{style}.hdf5") as f:
        for i, demo in enumerate(f):
            a = demo.actions; cl = np.where(a[:, 6] > 0.5)[0]
            if not len(cl): continue
            rel = []
            for row in demo.states[:cl[0] + 1]:
                env.set_sim_state(row); rel.append(env.eef_pos() - env.site_pos("handle_site"))
            rel = np.array(rel) * 1000
            ax.plot(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2], "-", color="0.6", lw=0.7, label="expert demos (to the grasp)" if i == 0 else None)
            ax.plot(np.hypot(*rel[-1, :2]), rel[-1, 2], "o", color="0.3", ms=3, label="demo grasp frame" if i == 0 else None)
    seen = set()
    for line in open(f"/tmp/od/{style}/episodes.jsonl"):
        rec = json.loads(line); r = replay(rec); rel = (r["eef"] - r["handle"]) * 1000
        a = np.array(rec["actions"]); cl = np.where(a[:, 6] > 0.5)[0]; end = cl[0] + 1 if len(cl) else len(rel)
        c, lab = ("tab:green", "policy, success") if rec["success"] else ("tab:red", "policy, failure")
        ax.plot(np.hypot(rel[:end, 0], rel[:end, 1]), rel[:end, 2], "-", color=c, lw=0.9, alpha=0.8, label=None if lab in seen else lab)
        seen.add(lab)
    ax.axhline(0, color="k", lw=0.5, ls=":")
    ax.set_xlim(0, 40); ax.set_ylim(-35, 80); ax.set_title(f"open_drawer {style} (seeds 60000-60019)", fontsize=9)
    ax.set_xlabel("lateral (xy) distance to handle, mm", fontsize=8)
axes[0].set_ylabel("height above handle, mm", fontsize=8)
axes[1].legend(fontsize=7, loc="upper right")
for ax in axes: ax.tick_params(labelsize=7)
fig.tight_layout(); fig.savefig(sys.argv[1], dpi=72)
