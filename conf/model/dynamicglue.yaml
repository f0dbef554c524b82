# DynamicGlue: sparse graph attention with epipolar cross-edge features.
_target_: dg_plugin.lit_module.MatcherModule
matcher: dynamicglue            # zoo name (dg_plugin.registry)
matcher_conf:
  descriptor_dim: 256           # width of the node embeddings
  input_dim: ${data.descriptor_dim}  # descriptor size of the data (128 SIFT, 256 points); a projection when != descriptor_dim
  n_layers: 9                   # number of (self, cross) layer pairs
  num_heads: 4                  # attention heads per TransformerConv
  k_self: 10                    # self-edges: nearest keypoints in the same image
  k_cross: 10                   # cross-edges: most similar descriptors in the other image
  filter_threshold: 0.1         # minimum assignment probability of a match
  edge_features: true           # epipolar + time features on cross-edges
  use_time: true                # include t_j - t_i in the edge features
  pair_norm: true               # PairNorm after every layer
  iterative: false              # rebuild cross-edges from the current embeddings each layer
  fast_path: auto               # auto | pyg | fast | compiled: dense k-neighbour attention when the graph is regular (compiled: torch.compile, inference)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4                    # the paper's learning rate
scheduler: null                 # e.g. {_target_: torch.optim.lr_scheduler.ExponentialLR, _partial_: true, gamma: 0.95}
scheduler_interval: epoch       # epoch | step
