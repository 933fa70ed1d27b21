# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, numpy as np, json
sys.path.insert(0, '/work/main')
from rollouts.datasets import open_demos
from interp.models.train import noop_mask
d = sys.argv[1]
for task in sys.argv[2:]:
  for style in ("default","quickly","slowly"):
    p=f"{d}/{task}_{style}.hdf5"
    kept=dropped=0; lens=[]; pert=[]; speeds=[]; nodes=0
    with open_demos(p) as f:
        for demo in f:
            a=demo.actions; k=noop_mask(a)&~demo.perturbed
            kept+=k.sum(); dropped+=(~noop_mask(a)).sum(); lens.append(len(a)); pert.append(demo.perturbed.any())
            nodes+=1
            speeds.append(np.linalg.norm(a[k][:, :3],axis=1))
    sp=np.concatenate(speeds)
    print(f"{task:14s} {style:8s} demos={nodes} kept={kept} noop_dropped={dropped} len mean={np.mean(lens):.0f} min={min(lens)} max={max(lens)} perturbed_demos={sum(pert)} |a_xyz| median={np.median(sp):.3f} p10={np.percentile(sp,10):.3f}")
