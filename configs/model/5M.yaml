# tdmpc2/common/__init__.py MODEL_SIZE[5] (num_q from config.yaml)
defaults:
  - model_schema
size: 5M
enc_dim: 256
mlp_dim: 512
latent_dim: 512
num_enc_layers: 2
num_q: 5
