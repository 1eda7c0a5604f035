# The walker "two projections" ablation (paper, section 4.1): the rotations are built from the pruning buffer
# under one sphere map (geodesic, A.1.2) and updated online under another (stereographic, A.1.1).
defaults:
  - agent_schema
name: sileo
skills:
  prune_sphere_map: geodesic
