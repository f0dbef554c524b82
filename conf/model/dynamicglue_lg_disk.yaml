# The shipped DynamicGlue-LG on DISK (docs/models/dynamicglue-lg-disk.md): the authors' LightGlue
# fine-tuned on this project's street scenes and photographs, the same model as
# `load_matcher("dynamicglue-lg-disk")`. eval.py / vo.py run it without a checkpoint;
# `python train.py model=dynamicglue_lg_disk data=<yours> features=disk` fine-tunes it further.
# The architecture and graphs come from the weights' config.json.
_target_: dg_plugin.lit_module.MatcherModule
matcher: dynamicglue-lg-disk    # zoo preset (dg_plugin.registry): dynamicglue_lg with the shipped weights
matcher_conf:
  input_dim: ${data.descriptor_dim}  # must be the weights' 128: features=disk
  filter_threshold: 0.5         # minimum assignment probability of a match: the shipped operating point, chosen on validation (model card)
  depth_confidence: 0.95        # inference early stopping; -1 disables
  width_confidence: 0.99        # inference point pruning; -1 disables
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-5                    # fine-tuning rate
scheduler: null
scheduler_interval: epoch
