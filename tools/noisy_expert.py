"""The scripted expert with Gaussian noise on its actions, on stage 1 (64 home starts, seed 1000):
how forgiving the grasp is under a finger model. Usage:
python tools/noisy_expert.py ARMATURE KP KV SIGMA[,SIGMA...] [ENV_KEY=VALUE ...]"""

import collections
import sys

import torch

from mixline.control.expert import CoffeeExpert
from mixline.envs.registry import make_env
from mixline.evaluation import run_episodes
from mixline.sim import franka
from mixline.train.config import make_config

arm, kp, kv = map(float, sys.argv[1:4])
sigmas = [float(s) for s in sys.argv[4].split(",")]
franka.FINGER_ARMATURE, franka.FINGER_KP, franka.FINGER_KV = arm, kp, kv
extra = dict(a.split("=") for a in sys.argv[5:])

torch.set_num_threads(1)

kw = dict(make_config("coffee/grasp_lift", "cpu", []).env)
for k in ("state_bank_fraction", "state_bank"):
    kw.pop(k, None)
kw.update(terminate_on_success=True, truncate_on_success=False, num_threads=0, compiled=False)
kw.update({k: float(v) for k, v in extra.items()})


class Noisy:
    def __init__(self, env, s):
        self.e, self.s, self.g = CoffeeExpert(env), s, torch.Generator().manual_seed(0)

    def act(self):
        a = self.e.act()
        return (a + self.s * torch.randn(a.shape, generator=self.g)).clamp(-1, 1)


for s in sigmas:
    env = make_env("coffee/grasp_lift", num_envs=64, seed=1000, **kw)
    r = run_episodes(env, Noisy(env, s), 64)
    env.close()
    print(
        f"arm {arm} kp {kp} kv {kv} {extra} sigma {s}: success {sum(r.success)}/64",
        dict(collections.Counter(r.failure)),
        flush=True,
    )
