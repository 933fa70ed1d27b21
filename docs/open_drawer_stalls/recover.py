# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
"""From each failed policy episode's stall state (policy actions replayed to step T), hand control
to the scripted expert (fresh phase machine) and see whether it recovers; no rendering."""
import sys, json, numpy as np
sys.path.insert(0, '/work/main')
from rollouts.env import TabletopEnv
from rollouts.experts import ScriptedExpert
T = 100
for path in sys.argv[1:]:
    n = ok = 0; lens = []
    for line in open(path):
        rec = json.loads(line)
        if rec["success"]: continue
        env = TabletopEnv(rec["task"], rec["style"] or "", render_images=False, max_steps=T + 200)
        env.reset(seed=rec["seed"])
        for a in rec["actions"][:T]: env.step(np.asarray(a))
        ex = ScriptedExpert(env, np.random.default_rng([rec["seed"], 7]))
        success = False
        for k in range(200):
            _, _, success, trunc, _ = env.step(ex.act())
            if success or trunc: break
        n += 1; ok += bool(success); lens.append(k + 1)
        env.close()
    print(f"{path}: expert from policy stall state at step {T}: {ok}/{n} recover, steps {lens}")
