"""mixline: hybrid online/offline RL for long-horizon bimanual manipulation."""
from mixline.config import ConfigError
from mixline.envs.registry import make_env

__version__ = "0.1.0"
__all__ = ["ConfigError", "__version__", "make_env"]
