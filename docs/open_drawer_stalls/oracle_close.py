# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
"""Oracle-trigger check: rerun the failed seeds with the shipped policy, but on the FIRST step where
the gripper is at handle height (|dz| < 6 mm) and within 15 mm laterally, replace that one action by
the expert's grasp frame [0,0,0,0,0,0,+1]; the policy acts alone before and after."""
import sys, json, numpy as np, torch
sys.path.insert(0, '/work/main')
from rollouts.env import TabletopEnv
from interp.models import resolve_model
from interp.models.tiny_vla import TinyVLA
torch.set_num_threads(1)
model = TinyVLA.from_pretrained(resolve_model("tiny-vla-default")); model.eval()
path, max_steps = sys.argv[1], int(sys.argv[2])
res = []
for line in open(path):
    rec = json.loads(line)
    if rec["success"]: continue
    env = TabletopEnv(rec["task"], rec["style"] or "", image_size=64, max_steps=max_steps)
    obs, _ = env.reset(seed=rec["seed"]); fired = None; success = False
    for t in range(max_steps):
        rel = (env.eef_pos() - env.site_pos("handle_site")) * 1000
        a = model.predict_action(obs, env.instruction)
        if fired is None and abs(rel[2]) < 6 and np.hypot(rel[0], rel[1]) < 15:
            fired = (t, rel.round(1).tolist()); a = np.array([0, 0, 0, 0, 0, 0, 1.0])
        obs, _, success, trunc, _ = env.step(a)
        if success or trunc: break
    env.close()
    res.append(dict(ep=rec["episode"], seed=rec["seed"], fired=fired, success=bool(success), length=t + 1))
    print(json.dumps(res[-1]), flush=True)
print(f"{path}: oracle one-frame close -> {sum(r['success'] for r in res)}/{len(res)} of the failed seeds succeed; fired in {sum(r['fired'] is not None for r in res)}")
