# @package _global_
# The paper's boosted (mixed) agent, section 4.2: 4 envs in torchrl's multi-process collection, 2 planning with
# skills and 2 with TD-MPC2's continuous planner, whose actions are recast to their nearest skill for the
# rotation updates. Ablation without composites: agent.skills.composites=false.
defaults:
  - /agent/agent_schema@agent
num_envs: 4
agent:
  name: sileo_boosted
  skills:
    continuous_envs: 2
