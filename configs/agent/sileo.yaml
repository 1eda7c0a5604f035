# SILEO (paper, section 4): TD-MPC2 pre-training, then every env plans over pruned skills whose dynamics are
# rotations. The TD-MPC2 settings are those of agent/tdmpc2.yaml (torchrl_sileo/config.py::AgentConfig); the
# skill settings are torchrl_sileo/config.py::SkillsConfig (16 primitives, at most 512 skills, pruning with the
# paper's mean + 2 std rule). Ablation without composites: agent.skills.composites=false.
defaults:
  - agent_schema
name: sileo
skills:
  # auto: chosen from the pruning buffer at each pruning that refits the normalisation (held-out error of
  # sqrt(d) * {1/4, 1/2, 1, 2} and 1; benchmarks/sphere_scale.md); a positive number fixes it; null: sqrt(d)
  sphere_scale: auto
