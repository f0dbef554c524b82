# The release DynamicGlue on DISK (docs/models/dynamicglue-disk.md): the weights shipped in the package, the same
# model as `load_matcher("dynamicglue-disk")`. eval.py / vo.py run it without a checkpoint;
# `python train.py model=dynamicglue_disk data=<yours> features=disk` fine-tunes it.
# The architecture (128-d, 5 layer pairs, input_dim 128) comes from the weights' config.json.
_target_: dg_plugin.lit_module.MatcherModule
matcher: dynamicglue-disk       # zoo preset (dg_plugin.registry): dynamicglue with weights=disk
matcher_conf:
  input_dim: ${data.descriptor_dim}  # must be the weights' 128: features=disk (trained on DISK)
  filter_threshold: 0.5         # minimum assignment probability of a match: the release's operating
                                # point, chosen on the validation splits (docs/models/dynamicglue-disk.md "Threshold")
  fast_path: auto               # auto | pyg | fast | compiled (see model=dynamicglue)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4                    # fine-tuning rate
scheduler: null
scheduler_interval: epoch
