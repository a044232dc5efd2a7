"""CEDA: cooperative multi-drone medical supply delivery in disaster response."""

from ceda.config import EnvConfig, RewardConfig
from ceda.env import DroneDeliveryEnv, VecDroneDeliveryEnv, parallel_env
from ceda.errors import CedaError, ConfigError

__version__ = "0.1.0"

__all__ = [
    "CedaError",
    "ConfigError",
    "DroneDeliveryEnv",
    "EnvConfig",
    "RewardConfig",
    "VecDroneDeliveryEnv",
    "__version__",
    "parallel_env",
]
