# Mutual nearest neighbour on descriptors: a baseline with nothing to train.
_target_: dg_plugin.lit_module.MatcherModule
matcher: mnn                    # zoo name (dg_plugin.registry)
matcher_conf:
  ratio_threshold: null         # Lowe's ratio test, e.g. 0.8; null disables it
  normalize: true               # L2-normalise descriptors first
