# SILEO (paper, section 4): TD-MPC2 pre-training, then every env plans over pruned skills whose dynamics are
# rotations. The TD-MPC2 settings are those of agent/tdmpc2.yaml (torchrl_sileo/config.py::AgentConfig); the
# skill settings are torchrl_sileo/config.py::SkillsConfig (16 primitives, at most 512 skills, pruning with the
# paper's mean + 2 std rule). Ablation without composites: agent.skills.composites=false.
defaults:
  - agent_schema
name: sileo
