# The shipped DynamicGlue for XFeat (docs/models/dynamicglue-xfeat.md): the authors' LighterGlue
# fine-tuned with dense self attention and the cross graph built once on this project's street
# scenes and photographs, the same model as `load_matcher("dynamicglue-xfeat")`. eval.py / vo.py run it without a checkpoint;
# `python train.py model=dynamicglue_xfeat data=<yours> features=xfeat` fine-tunes it further.
# The architecture and graphs come from the weights' config.json.
_target_: dg_plugin.lit_module.MatcherModule
matcher: dynamicglue-xfeat      # zoo preset (dg_plugin.registry): dynamicglue_lg with the shipped weights
matcher_conf:
  input_dim: ${data.descriptor_dim}  # must be the weights' 64: features=xfeat
  filter_threshold: 0.3         # minimum assignment probability of a match: the shipped operating point, chosen on validation (model card)
  depth_confidence: 0.95        # inference early stopping (LightGlue's rule, trained with it); -1 disables
  width_confidence: 0.95        # inference point pruning; -1 disables (LighterGlue's setting)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-5                    # fine-tuning rate
scheduler: null
scheduler_interval: epoch
