# HPatches sequences (Balntas et al. 2017), evaluation only: the published
# hpatches-sequences-release folder, <seq>/{1..6}.ppm and H_1_2..H_1_6; pairs (1, k), k = 2..6
# (datamodules/hpatches.py). 116 sequences: 57 i_ (illumination), 59 v_ (viewpoint).
#   python eval.py model=mnn data=hpatches data.root=/data/hpatches-sequences-release
# Pairs carry H_0to1 (no K / T_0to1): the metrics log test/h_auc@1/3/5, no pose AUC.
_target_: datamodules.hpatches.HPatchesDataModule
root: null                      # the hpatches-sequences-release folder
cache_dir: ${paths.cache_dir}   # features land in <cache_dir>/hpatches/features/
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
subset: all                     # all | i (illumination) | v (viewpoint) sequences
resize: 640                     # longer image side after resizing, pixels (H follows); null = as is
match_px: 3.0                   # nearest keypoint this close to the projection (mutual): a match
unmatchable_px: 5.0             # no keypoint this close, or outside the other image: -1
batch_size: 1                   # pairs per batch (image sizes differ between sequences)
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
seed: 0                         # unused (no training split), kept for the shared dataloaders
