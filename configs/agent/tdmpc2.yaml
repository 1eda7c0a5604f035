# TD-MPC2 with the official settings: every default is in torchrl_sileo/config.py::AgentConfig, each taken from
# tdmpc2/config.yaml (planning: horizon 3, 512 samples, 64 elites, 24 policy trajectories, temperature 0.5,
# std in [0.05, 2], 6 iterations; training: batch 256, coefficients 20 / 0.1 / 0.1, rho 0.5, lr 3e-4 with the
# encoder at 0.3x, grad clip 20, tau 0.01; discount from the episode length).
# Ours: agent.dynamics=mlp (TD-MPC2's dynamics MLP, the published agent) | rotation (the latent rotated by the
# action on SimNorm's sphere, torchrl_sileo.agents.ActionRotationDynamics; planned and trained as the MLP).
defaults:
  - agent_schema
name: tdmpc2
