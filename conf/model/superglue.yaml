# SuperGlue: attentional GNN and Sinkhorn optimal transport with a learned dustbin.
_target_: dg_plugin.lit_module.MatcherModule
matcher: superglue              # zoo name (dg_plugin.registry)
matcher_conf:
  descriptor_dim: 256           # width of the embeddings (published: 256)
  input_dim: ${data.descriptor_dim}  # descriptor size of the data (128 SIFT, 256 points); a projection when != descriptor_dim
  keypoint_encoder: [32, 64, 128, 256]  # hidden widths of the keypoint MLP (x, y, score) -> descriptor_dim
  # message-passing layers in order (published: self, cross, 9 times)
  gnn_layers: [self, cross, self, cross, self, cross, self, cross, self, cross, self, cross, self, cross, self, cross, self, cross]
  num_heads: 4                  # attention heads
  sinkhorn_iterations: 100      # Sinkhorn iterations
  match_threshold: 0.2          # minimum assignment probability of a mutual-max match
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4                    # SuperGlue's learning rate
scheduler: null                 # e.g. {_target_: torch.optim.lr_scheduler.ExponentialLR, _partial_: true, gamma: 0.95}
scheduler_interval: epoch       # epoch | step
