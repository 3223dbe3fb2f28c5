"""How good is the warm start's clone alone on a stage? Runs `mixline.train.warm_start` (the cpu
preset's model and env keys, plus --set overrides of the warm_start section) on TASK starting from
TRAIN_BANK, then scores the clone deterministically on 64 episodes from HELDOUT_BANK.

Usage: python tools/bc_stage.py TASK TRAIN_BANK HELDOUT_BANK [warm_start.KEY=VALUE ...]
"""

import collections
import sys

import torch

from mixline.envs.registry import make_env
from mixline.evaluation import run_episodes
from mixline.train.actor import PolicyActor
from mixline.train.config import make_config
from mixline.train.heldout import heldout_env_config
from mixline.train.warm_start import clone_expert

task, train_bank, heldout_bank = sys.argv[1:4]
torch.set_num_threads(2)
cfg = make_config(task, "cpu", [f"env.state_bank={train_bank}", *sys.argv[4:]])
env_probe = make_env(task, num_envs=1, **{**cfg.env, "compiled": False})
model = cfg.ppo.build_model(env_probe.obs_dim, env_probe.action_dim, groups=env_probe.task.action_groups)
env_probe.close()
info = clone_expert(model, task, cfg.env, cfg.warm_start, seed=7, log=print)
env = make_env(task, num_envs=64, seed=1000, **heldout_env_config(task, cfg.env, heldout_bank))
run = run_episodes(env, PolicyActor(env, model), 64)
env.close()
print(f"clone on {task} held-out starts: {sum(run.success)}/64", dict(collections.Counter(run.failure)), info)
