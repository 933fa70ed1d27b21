# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, json, numpy as np
import os; sys.path.insert(0, os.path.dirname(os.path.abspath(__file__))); sys.path.insert(0, '/work/main')
from analyze import replay
path, eps = sys.argv[1], [int(x) for x in sys.argv[2].split(',')]
for line in open(path):
    rec = json.loads(line)
    if rec["episode"] not in eps: continue
    r = replay(rec); a = np.array(rec["actions"]); rel = (r["eef"] - r["handle"]) * 1000
    print("episode", rec["episode"], "success", rec["success"])
    steps = list(range(0, min(60, len(a)))) + list(range(60, len(a), 20))
    for t in steps:
        print(f"t={t:3d} rel_mm={np.round(rel[t],1)} a={np.round(a[t,[0,1,2,6]],3)} finger={r['finger'][t]:.4f} drawer={r['drawer'][t]:.4f}")
