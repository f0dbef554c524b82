# DynamicGlue sized for a 2-core CPU: the default of train.py / `make train` (about 10 minutes).
# The same architecture as model=dynamicglue (the paper's 256-d, 9 layer pairs), narrower and
# shallower, with a 10x higher learning rate. Measured on `points` after 600 steps: 128-d / 5
# layers reached a lower loss per CPU-minute than 64-d / 3 layers (see the core issue's note).
defaults:
  - dynamicglue
  - _self_

matcher_conf:
  descriptor_dim: 128           # node embedding width (paper: 256)
  input_dim: ${data.descriptor_dim}  # descriptor size of the data (128 SIFT, 256 points); a projection when != descriptor_dim
  n_layers: 5                   # (self, cross) layer pairs (paper: 9)
optimizer:
  lr: 1.0e-3                    # paper: 1e-4 with batch 32 for far longer runs
