"""Per-episode trace of a stage-1 policy (or `expert`) on home starts, seed 1000: when each arm has
its pads around its object, when both fingers touch it, how high it rose, the cup's worst tilt, and
how the episode ended. Usage: python tools/stage1_rollouts.py CHECKPOINT|expert [NUM_ENVS]
(traces saved to /tmp/rollout_diag_*.npz)."""

import sys

import numpy as np
import torch

from mixline.envs.registry import make_env
from mixline.tasks.coffee import rewards
from mixline.train.actor import LoadedPolicy

torch.set_num_threads(1)
ck = sys.argv[1]
n = int(sys.argv[2]) if len(sys.argv) > 2 else 64
if ck == "expert":
    from mixline.train.config import make_config

    kw = dict(make_config("coffee/grasp_lift", "cpu", []).env)
else:
    loaded = LoadedPolicy(ck)
    kw = dict(loaded.env)
kw.pop("state_bank_fraction", None)
kw.pop("state_bank", None)
kw.update(terminate_on_success=True, truncate_on_success=False, num_threads=0)
env = make_env("coffee/grasp_lift", num_envs=n, seed=1000, **kw)
if ck == "expert":
    from mixline.control.expert import CoffeeExpert

    actor = CoffeeExpert(env)
else:
    actor = loaded.actor(env, "auto")
env.reset()
T = 500
rec = {k: [] for k in ["ready", "held", "h", "d", "tilt", "cupv", "fing", "cupxy"]}
done_at = np.full(n, -1)
why = [""] * n
succ = np.zeros(n, bool)
fnames = None
for t in range(T):
    st = env.task.state()
    rec["ready"].append((rewards.around(st) >= 1.5).numpy())
    rec["held"].append(st.held.numpy())
    rec["h"].append(st.obj_height.numpy())
    rec["d"].append(st.grip_distance.numpy())
    rec["tilt"].append(np.degrees(np.arccos(st.cup_up[:, 2].clamp(-1, 1).numpy())))
    rec["cupv"].append(st.obj_lin_vel[:, 1].norm(dim=-1).numpy())
    rec["fing"].append(st.q[:, [7, 8, 16, 17]].numpy())
    rec["cupxy"].append(st.obj_pos[:, 1].numpy())
    _, _, _, _, info = env.step(actor.act())
    if "episode" in info:
        fnames = fnames or [k for k in info if k.startswith("failure/")]
        for k, i in enumerate(info["episode"]["env_ids"].tolist()):
            if done_at[i] < 0:
                done_at[i] = t
                succ[i] = bool(info["episode"]["success"][k])
                why[i] = next((f.split("/")[1] for f in fnames if bool(info[f][i])), "ok" if succ[i] else "timeout")
    if (done_at >= 0).all():
        break
R = {k: np.array(v) for k, v in rec.items()}


def first(x):  # first index where x true, -1
    return int(np.argmax(x)) if x.any() else -1


print("env why  end | spoon: ready held h_max | cup: ready held h_max | tilt_max cup_vmax")
for i in range(n):
    e = done_at[i] if done_at[i] >= 0 else T - 1
    s = slice(0, e + 1)
    arms = [
        f"{first(R['ready'][s, i, k]):4d} {first(R['held'][s, i, k]):4d} {R['h'][s, i, k].max():.3f}" for k in (0, 1)
    ]
    print(
        f"{i:3d} {why[i]:10s} {e:3d} | {arms[0]} | {arms[1]} | {R['tilt'][s, i].max():5.1f} {R['cupv'][s, i].max():.2f}"
        f" | last: held {R['held'][e, i].astype(int)} h {np.round(R['h'][e, i], 3)} d {np.round(R['d'][e, i], 3)}"
    )
np.savez(f"/tmp/rollout_diag_{ck.replace('/', '_')}.npz", done_at=done_at, why=np.array(why), **R)
