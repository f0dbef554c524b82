# @package _global_
# The README's DISK table: MNN, the authors' pretrained LightGlue as shipped (adaptive), and the
# checkpoints of experiment=zoo_street_disk, on the street test split (a multirun by itself):
#   python eval.py experiment=compare_street_disk
# writes comparison.md / comparison.csv / plots in its sweep folder. The same rows on real
# photographs: `python eval.py experiment=compare_street_disk data=homography`.
defaults:
  - override /data: street
  - override /features: disk

tags: [street, compare, disk]

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: mnn,lightglue_pretrained,lightglue_finetune,lightglue,dynamicglue_cpu   # one row each

# model name -> weights (lightglue_pretrained needs none: the authors' weights).
ckpts:
  lightglue_finetune: ${paths.log_dir}/train/multiruns/zoo_street_disk
  lightglue: ${paths.log_dir}/train/multiruns/zoo_street_disk
  dynamicglue_cpu: ${paths.log_dir}/train/multiruns/zoo_street_disk
