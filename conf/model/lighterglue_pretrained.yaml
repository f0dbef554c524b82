# LighterGlue: XFeat's small LightGlue (6 layers, 96-d, 1 head) from the authors' weights.
# `python train.py model=lighterglue_pretrained features=xfeat` fine-tunes from them;
# eval.py / vo.py run them without a checkpoint. Full depth and width (no point pruning):
#   model.matcher_conf.depth_confidence=-1 model.matcher_conf.width_confidence=-1
_target_: dg_plugin.lit_module.MatcherModule
matcher: lightglue              # zoo name (dg_plugin.registry); same as `load_matcher("lighterglue-xfeat")`
matcher_conf:
  weights: xfeat                # authors' weights (verlab/accelerated_features' LighterGlue)
  input_dim: ${data.descriptor_dim}  # must be the weights' 64: features=xfeat (the architecture comes from the weights)
  filter_threshold: 0.1         # minimum assignment probability of a match (authors': 0.1)
  depth_confidence: -1          # inference early stopping: ratio of confident points; -1 disables (authors': off)
  width_confidence: 0.95        # inference point pruning: prune if matchability <= 1 - this; -1 disables (authors': 0.95)
  confidence_loss_weight: 1.0   # weight of the confidence-token BCE in the training loss (0: keep the authors' tokens untrained)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-5                    # fine-tuning rate (1e-5 .. 1e-4; training from scratch uses 1e-4)
scheduler: null                 # e.g. {_target_: torch.optim.lr_scheduler.ExponentialLR, _partial_: true, gamma: 0.95}
scheduler_interval: epoch       # epoch | step
