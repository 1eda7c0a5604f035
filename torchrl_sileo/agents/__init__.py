"""Agents: one builder per agent name, so the train recipe picks an agent by configuration."""

from __future__ import annotations

from torchrl_sileo.agents.fast_mish import FastMish
from torchrl_sileo.agents.replay import ReplayStore
from torchrl_sileo.agents.reward_tuning import RewardTuning
from torchrl_sileo.agents.rotation_dynamics import ActionRotationDynamics, with_rotation_dynamics
from torchrl_sileo.agents.sileo import SileoAgent
from torchrl_sileo.agents.skill_heads import SkillActionValue, SkillReward, SkillValue
from torchrl_sileo.agents.skill_policy import SkillPolicy
from torchrl_sileo.agents.sphere_dynamics import SphereDynamics
from torchrl_sileo.agents.sphere_fit import LearnedSphereFit
from torchrl_sileo.agents.state_rotation_dynamics import StateRotationDynamics
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent, make_tdmpc2_modules, tdmpc2_discount
from torchrl_sileo.agents.tdmpc2_loss import SampledPairTdMpc2Loss
from torchrl_sileo.agents.tdmpc2_planner import BatchedTdMpc2Planner

__all__ = [
    "ActionRotationDynamics",
    "BatchedTdMpc2Planner",
    "FastMish",
    "LearnedSphereFit",
    "ReplayStore",
    "RewardTuning",
    "SampledPairTdMpc2Loss",
    "SileoAgent",
    "SkillActionValue",
    "SkillPolicy",
    "SkillReward",
    "SkillValue",
    "SphereDynamics",
    "StateRotationDynamics",
    "TdMpc2Agent",
    "make_tdmpc2_modules",
    "tdmpc2_discount",
    "with_rotation_dynamics",
]
