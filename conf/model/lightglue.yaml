# LightGlue: dense self / cross attention, deep supervision, early stopping and point pruning.
_target_: dg_plugin.lit_module.MatcherModule
matcher: lightglue              # zoo name (dg_plugin.registry)
matcher_conf:
  descriptor_dim: 256           # width of the embeddings (published: 256)
  input_dim: ${data.descriptor_dim}  # descriptor size of the data (128 SIFT, 256 points); a projection when != descriptor_dim
  n_layers: 9                   # number of (self, cross) layers, each with an assignment head
  num_heads: 4                  # attention heads
  filter_threshold: 0.1         # minimum assignment probability of a match
  depth_confidence: 0.95        # inference early stopping: ratio of confident points; -1 disables
  width_confidence: 0.99        # inference point pruning: prune if matchability <= 1 - this; -1 disables
  confidence_loss_weight: 1.0   # weight of the confidence-token BCE in the training loss (0: untrained tokens)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4                    # LightGlue's learning rate
scheduler: null                 # e.g. {_target_: torch.optim.lr_scheduler.ExponentialLR, _partial_: true, gamma: 0.95}
scheduler_interval: epoch       # epoch | step
