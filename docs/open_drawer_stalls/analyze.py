# Diagnosis script for docs/open_drawer_stalls.md; expects the evaluate runs in /tmp/od/<style> and the suite in /tmp/demos.
"""Replay recorded episodes (actions) in the env without rendering; per-step handle/eef/drawer/finger."""
import sys, json, numpy as np
sys.path.insert(0, '/work/main')
from rollouts.env import TabletopEnv

def replay(rec, max_steps=300):
    env = TabletopEnv(rec["task"], rec["style"] or "", render_images=False, max_steps=max_steps)
    env.reset(seed=rec["seed"])
    out = {"eef": [env.eef_pos()], "handle": [env.site_pos("handle_site")], "drawer": [env.drawer_qpos()],
           "finger": [env.gripper_qpos()[0]]}
    for a in rec["actions"]:
        env.step(np.asarray(a))
        out["eef"].append(env.eef_pos()); out["handle"].append(env.site_pos("handle_site"))
        out["drawer"].append(env.drawer_qpos()); out["finger"].append(env.gripper_qpos()[0])
    env.close()
    return {k: np.array(v) for k, v in out.items()}

def summarize(rec, r):
    a = np.array(rec["actions"]); eef_rec = np.array(rec["eef_positions"])
    err = np.abs(r["eef"][:len(eef_rec)] - eef_rec).max()
    g = a[:, 6]
    close = np.where(g > 0.5)[0]
    first_close = int(close[0]) if len(close) else None
    off = (r["eef"][first_close] - r["handle"][first_close]) if first_close is not None else None
    rel = r["eef"] - r["handle"]
    d_end = np.linalg.norm(rel[-1])
    last = slice(-50, None)
    speed_last = np.linalg.norm(a[last, :3], axis=1).mean()
    disp_last = np.linalg.norm(r["eef"][-1] - r["eef"][-51]) if len(r["eef"]) > 51 else np.nan
    # where: min distance to handle before any closing, min distance to above-handle point
    pre = slice(0, first_close if first_close is not None else len(a))
    min_d = np.linalg.norm(rel[pre], axis=1).min()
    return dict(ep=rec["episode"], seed=rec["seed"], success=rec["success"], length=rec["length"], replay_err=float(err),
                first_close=first_close, close_offset=None if off is None else np.round(off*1000, 1).tolist(),
                n_close_steps=int(len(close)), n_open_after=int(((g < 0.5)[first_close:]).sum()) if first_close is not None else None,
                max_drawer=float(r["drawer"].min()), end_rel_mm=np.round(rel[-1]*1000, 1).tolist(),
                min_dist_pre_close_mm=round(float(min_d)*1000, 1),
                mean_speed_last50=round(float(speed_last), 3), disp_last50_mm=round(float(disp_last)*1000, 1),
                end_finger=round(float(r["finger"][-1]), 4), end_grip_cmd=float(g[-1]))

if __name__ == "__main__":
    for path in sys.argv[1:]:
        print("==", path)
        for line in open(path):
            rec = json.loads(line)
            s = summarize(rec, replay(rec))
            print(json.dumps(s))
