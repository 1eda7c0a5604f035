# tdmpc2/common/__init__.py MODEL_SIZE[1]
defaults:
  - model_schema
size: 1M
enc_dim: 256
mlp_dim: 384
latent_dim: 128
num_enc_layers: 2
num_q: 2
