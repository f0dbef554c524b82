# LightGlue from the authors' weights (cvg/LightGlue, trained on MegaDepth), to evaluate or fine-tune.
# `python train.py model=lightglue_pretrained data=street features=disk` fine-tunes from them;
# eval.py / vo.py run them without a checkpoint. Full depth (every layer on every point):
#   model.matcher_conf.depth_confidence=-1 model.matcher_conf.width_confidence=-1
_target_: dg_plugin.lit_module.MatcherModule
matcher: lightglue              # zoo name (dg_plugin.registry); same as `load_matcher("lightglue-disk")`
matcher_conf:
  weights: disk                 # authors' weights: disk | aliked (both 128-d features; see lighterglue_pretrained for xfeat)
  input_dim: ${data.descriptor_dim}  # must be the weights' 128: features=disk or aliked (the architecture comes from the weights)
  filter_threshold: 0.1         # minimum assignment probability of a match (authors': 0.1)
  depth_confidence: 0.95        # inference early stopping: ratio of confident points; -1 disables (authors': 0.95)
  width_confidence: 0.99        # inference point pruning: prune if matchability <= 1 - this; -1 disables (authors': 0.99)
  confidence_loss_weight: 1.0   # weight of the confidence-token BCE in the training loss (0: keep the authors' tokens untrained)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-5                    # fine-tuning rate (1e-5 .. 1e-4; training from scratch uses 1e-4)
scheduler: null                 # e.g. {_target_: torch.optim.lr_scheduler.ExponentialLR, _partial_: true, gamma: 0.95}
scheduler_interval: epoch       # epoch | step
