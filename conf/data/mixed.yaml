# Two datamodules at once (datamodules/mixed.py): the primary's validation and test splits and
# most training batches, and after every `secondary_every` of its batches one training batch of
# the secondary. Each batch holds pairs of one datamodule, with its own ground truth. The
# release recipe's stage 2 variant keeps the homography photographs in view while it learns the
# street's moving objects (conf/experiment/release_disk_street_mixed.yaml). Set the inner
# datamodules through data.primary.* and data.secondary.*.
defaults:
  - street@primary
  - homography@secondary
  - _self_

_target_: datamodules.mixed.MixedDataModule
secondary_every: 4              # primary batches between two secondary batches (>= 1)
seed: 0                         # seed of the batch order (per epoch; resumable)
descriptor_dim: ${data.primary.descriptor_dim}  # what the models read; both inner ones must agree
secondary_labels: true          # false: the secondary training pairs are pairs without labels, learnt only from a teacher (model.teacher)
