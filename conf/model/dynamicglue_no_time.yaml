# Ablation of DynamicGlue: the time feature zeroed.
defaults:
  - dynamicglue
  - _self_

matcher_conf:
  use_time: false
