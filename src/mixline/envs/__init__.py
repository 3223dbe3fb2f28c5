from mixline.envs.batched import BatchedEnv
from mixline.envs.registry import REGISTRY, make_env

__all__ = ["REGISTRY", "BatchedEnv", "make_env"]
