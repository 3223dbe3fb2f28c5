"""Can BC of the scripted expert give PPO a starting policy? Collects expert (obs, action) pairs on
stage-1 home starts (seed 7; NOISE on the actions sent, clean labels), fits the cpu preset's
per-arm actor means, and scores the clone deterministically on 64 home starts (seed 1000); the
clone is saved to /tmp/bc_model.pt. Usage: python tools/bc_expert.py EPISODES EPOCHS [NOISE]"""

import collections
import sys
import time

import torch

from mixline.algos.ppo import PPOConfig
from mixline.control.expert import CoffeeExpert
from mixline.envs.registry import make_env
from mixline.evaluation import run_episodes
from mixline.train.actor import PolicyActor
from mixline.train.config import make_config

torch.set_num_threads(2)
episodes = int(sys.argv[1])
epochs = int(sys.argv[2])
noise = float(sys.argv[3]) if len(sys.argv) > 3 else 0.0
_cfg = make_config("coffee/grasp_lift", "cpu", [])
cfgj = {"env": dict(_cfg.env), "ppo": {k: getattr(_cfg.ppo, k) for k in _cfg.ppo.__dataclass_fields__}}
kw = dict(cfgj["env"])
[kw.pop(k, None) for k in ("state_bank_fraction", "state_bank")]
kw.update(terminate_on_success=True, truncate_on_success=False, num_threads=0, compiled=False)
env = make_env("coffee/grasp_lift", num_envs=64, seed=7, **kw)
ex = CoffeeExpert(env)
g = torch.Generator().manual_seed(0)
obs_l, act_l = [], []
t0 = time.time()


class Rec:
    def act(self):
        a = ex.act()
        obs_l.append(env.last_obs.clone())
        act_l.append(a.clone())
        return (a + noise * torch.randn(a.shape, generator=g)).clamp(-1, 1) if noise else a


r = run_episodes(env, Rec(), episodes)
print(
    "collected",
    len(obs_l) * 64,
    "samples, expert success",
    sum(r.success),
    "/",
    episodes,
    f"{time.time() - t0:.0f}s",
    flush=True,
)
obs_all, act_all = torch.cat(obs_l), torch.cat(act_l)
pc = dict(cfgj["ppo"])
pc = {k: (tuple(v) if isinstance(v, list) else v) for k, v in pc.items() if k in PPOConfig.__dataclass_fields__}
model = PPOConfig(**pc).build_model(env.obs_dim, env.action_dim, groups=env.task.action_groups)
model.obs_norm.update(obs_all)
opt = torch.optim.Adam(model.parameters(), lr=1e-3)
t0 = time.time()
for ep in range(epochs):
    perm = torch.randperm(len(obs_all))
    tot = 0
    for i in range(0, len(obs_all), 512):
        idx = perm[i : i + 512]
        loss = ((model(obs_all[idx]) - act_all[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        tot += loss.item() * len(idx)
    if ep % 10 == 0 or ep == epochs - 1:
        print(f"epoch {ep} mse {tot / len(obs_all):.4f} {time.time() - t0:.0f}s", flush=True)
env.close()
env = make_env("coffee/grasp_lift", num_envs=64, seed=1000, **kw)
r = run_episodes(env, PolicyActor(env, model), 64)
print("BC policy on home starts (seed 1000):", sum(r.success), "/64", dict(collections.Counter(r.failure)))
torch.save(model.state_dict(), "/tmp/bc_model.pt")
