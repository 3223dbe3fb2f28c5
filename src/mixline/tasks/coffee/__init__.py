from mixline.tasks.coffee.config import STAGE_DEFAULTS, CoffeeConfig
from mixline.tasks.coffee.observation import OBS_DIM, OBS_LAYOUT
from mixline.tasks.coffee.task import ACTION_DIM, CoffeeTask

__all__ = ["ACTION_DIM", "OBS_DIM", "OBS_LAYOUT", "STAGE_DEFAULTS", "CoffeeConfig", "CoffeeTask"]
