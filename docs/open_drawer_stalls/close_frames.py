# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
import sys, numpy as np
sys.path.insert(0, '/work/main')
from rollouts.datasets import open_demos
from interp.models.train import noop_mask
from interp.models.tiny_vla import NormStats
import json
ns = json.load(open('/work/main/interp/models/checkpoints/tiny-vla-default/norm_stats.json'))['action']
q01, q99 = np.array(ns['q01']), np.array(ns['q99'])
tot_all = 0
for f in sorted(__import__('glob').glob(sys.argv[1] + '/*.hdf5')):
    zero = close = kept = clipx = 0
    with open_demos(f) as df:
        for demo in df:
            a = demo.actions; k = noop_mask(a) & ~demo.perturbed; ak = a[k]
            kept += len(ak)
            z = np.abs(ak[:, :3]).max(1) < 1e-6; zero += z.sum()
            sw = np.r_[False, ak[1:, 6] != ak[:-1, 6]]; close += sw.sum()
            clipx += ((ak[:, :3] > q99[:3]) | (ak[:, :3] < q01[:3])).any(1).sum()
    tot_all += kept
    print(f"{f.split('/')[-1]:34s} kept {kept:5d}  zero-translation frames {zero:3d}  gripper-switch frames {close:3d} ({100*close/kept:.1f}%)  frames with a translation component outside q01/q99 {clipx:4d} ({100*clipx/kept:.0f}%)")
print("total kept", tot_all)
