# Ablation of DynamicGlue: cross layers without edge features.
defaults:
  - dynamicglue
  - _self_

matcher_conf:
  edge_features: false
