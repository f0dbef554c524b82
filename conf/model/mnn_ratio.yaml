# Mutual nearest neighbour with Lowe's ratio test.
defaults:
  - mnn
  - _self_

matcher_conf:
  ratio_threshold: 0.8          # second / first neighbour distance
