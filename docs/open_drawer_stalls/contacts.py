# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, json, numpy as np, mujoco
sys.path.insert(0, '/work/main')
from rollouts.env import TabletopEnv
path, eps = sys.argv[1], [int(x) for x in sys.argv[2].split(',')]
for line in open(path):
    rec = json.loads(line)
    if rec["episode"] not in eps: continue
    env = TabletopEnv(rec["task"], rec["style"] or "", render_images=False, max_steps=400)
    env.reset(seed=rec["seed"])
    for a in rec["actions"][:150]: env.step(np.asarray(a))
    m, d = env.model, env.data
    pairs = sorted({tuple(sorted((m.geom(c.geom1).name or f"g{c.geom1}", m.geom(c.geom2).name or f"g{c.geom2}"))) for c in d.contact[:d.ncon]})
    rel = (env.eef_pos() - env.site_pos("handle_site")) * 1000
    print(rec["style"], "ep", rec["episode"], "rel", rel.round(1), "last action", np.round(rec["actions"][149], 2), "contacts:", [p for p in pairs if 'finger' in p[0] or 'finger' in p[1] or 'gripper' in p[0]+p[1] or 'hand' in p[0]+p[1] or 'palm' in p[0]+p[1]])
