# tdmpc2/common/__init__.py MODEL_SIZE[19] (num_q from config.yaml)
defaults:
  - model_schema
size: 19M
enc_dim: 1024
mlp_dim: 1024
latent_dim: 768
num_enc_layers: 3
num_q: 5
