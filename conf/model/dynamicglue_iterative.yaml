# Ablation of DynamicGlue: cross-edges and their features recomputed after every layer.
defaults:
  - dynamicglue
  - _self_

matcher_conf:
  iterative: true
