# Ablation of DynamicGlue: no PairNorm after the layers.
defaults:
  - dynamicglue
  - _self_

matcher_conf:
  pair_norm: false
