"""The world: the batched core, its PettingZoo interface, observation layout and viewer."""

from ceda.env.core import ActionError, StepResult, VecDroneDeliveryEnv
from ceda.env.metrics import METRIC_KEYS, episode_record
from ceda.env.observation import ABLATION_GROUPS, ObservationLayout, joint_observations
from ceda.env.pettingzoo_env import DroneDeliveryEnv, env, parallel_env
from ceda.env.reward import MILESTONE_TERMS, REWARD_TERMS, STEP_TERMS
from ceda.env.types import NUM_ACTIONS, Action, PatientStatus, WorldState

__all__ = [
    "ABLATION_GROUPS",
    "METRIC_KEYS",
    "MILESTONE_TERMS",
    "NUM_ACTIONS",
    "REWARD_TERMS",
    "STEP_TERMS",
    "Action",
    "ActionError",
    "DroneDeliveryEnv",
    "ObservationLayout",
    "PatientStatus",
    "StepResult",
    "VecDroneDeliveryEnv",
    "WorldState",
    "env",
    "episode_record",
    "joint_observations",
    "parallel_env",
]
