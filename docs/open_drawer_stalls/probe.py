# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
"""Counterfactual instruction probe at the handle: replay a policy episode (rendered, 64x64), and at
each step from 30 mm above the handle until 8 steps after it first reaches handle height, ask the
shipped policy for its action under the default / quickly / slowly instruction on the SAME
observation; report greedy gripper and P(gripper token > 0.5)."""
import sys, json, numpy as np, torch
sys.path.insert(0, '/work/main')
from rollouts.env import TabletopEnv
from rollouts.tasks import instruction_for
from interp.models import resolve_model
from interp.models.tiny_vla import TinyVLA
torch.set_num_threads(1)
model = TinyVLA.from_pretrained(resolve_model("tiny-vla-default"))
model.eval()
INSTR = {s: instruction_for("open_drawer", s) for s in ("", "quickly", "slowly")}
close_bins = model.bins.value_to_bin(np.array([0.5]))[0]

def probe(obs_list):
    out = {}
    for s, text in INSTR.items():
        embeds, mask, _, _ = model._prefix_for(obs_list, [text] * len(obs_list))
        ids = model.decode_action_ids(embeds, mask)
        with torch.inference_mode():
            logits = model.action_logits(model.prepare_images(obs_list), *model.prepare_instructions([text] * len(obs_list)),
                                         model.prepare_states(obs_list), ids)
        p = torch.softmax(logits[:, 6, model.bins.first_id:], -1)       # bins in id order: id = V-1-b
        bins_desc = torch.arange(model.bins.n_bins - 1, -1, -1)          # column j is bin n_bins-1-j ... check below
        pb = torch.zeros_like(p); pb[:, :] = p.flip(-1)                  # pb[:, b] = P(bin b)
        out[s or "default"] = (model.ids_to_action(ids.numpy()), pb[:, close_bins:].sum(-1).numpy())
    return out

path, which = sys.argv[1], sys.argv[2]          # which: failed|success|all
maxn = int(sys.argv[3]) if len(sys.argv) > 3 else 99
n = 0
for line in open(path):
    rec = json.loads(line)
    if which == "failed" and rec["success"] or which == "success" and not rec["success"]: continue
    n += 1
    if n > maxn: break
    env = TabletopEnv(rec["task"], rec["style"] or "", image_size=64, max_steps=400)
    obs, _ = env.reset(seed=rec["seed"])
    rows, obs_list, crossed = [], [], None
    for t, a in enumerate(rec["actions"]):
        rel = (env.eef_pos() - env.site_pos("handle_site")) * 1000
        if rel[2] < 30 and np.hypot(rel[0], rel[1]) < 25:
            if crossed is None and rel[2] < 2: crossed = t
            obs_list.append(obs); rows.append((t, rel.round(1), np.asarray(a)))
            if crossed is not None and t >= crossed + 6: break
        obs, *_ = env.step(np.asarray(a))
    env.close()
    if not obs_list: continue
    res = probe(obs_list)
    print(f"--- {rec['style']} ep {rec['episode']} seed {rec['seed']} success {rec['success']}")
    for i, (t, rel, a) in enumerate(rows):
        cells = "  ".join(f"{s}: g={res[s][0][i,6]:+.2f} P(close)={res[s][1][i]:.2f} dz={res[s][0][i,2]:+.2f}" for s in res)
        print(f"t={t:3d} rel={rel}  ran g={a[6]:+.2f}  | {cells}")
