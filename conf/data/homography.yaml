# Real photographs warped by random homographies, with photometric changes and exact ground
# truth (datamodules/homography.py; SuperGlue / LightGlue-style homography pre-training).
# Default photographs: 15 real photos bundled in the scikit-image wheel (skimage/data/):
# astronaut, brick, camera, chelsea, clock_motion, coffee, coins, grass, gravel,
# hubble_deep_field, ihc, motorcycle_left/right, retina, rocket. Licences (from the skimage.data
# docstrings): public domain (NASA, SpaceX) or CC0, coins / ihc "no known copyright
# restrictions", motorcycle = Middlebury 2014 stereo (no licence stated; cite the dataset).
# Synthetic or tiny images (chessboard, phantom, horse, text, logo, color wheel) are left out.
# Photographs, not pairs, are split, so test pairs show unseen scenes; with the default rule the
# test photos are astronaut, camera, retina and the val photos coffee, motorcycle_left/right.
# Pairs carry H_0to1 (no K / T_0to1): the metrics log {val,test}/h_auc@1/3/5, no pose AUC, and
# checkpoints then follow val/h_auc@5 by themselves (callbacks/checkpoint.py). Keep OpenCV's sample images for
# evaluation only: python eval.py data=homography data.root=/usr/share/doc/opencv-doc/examples/data
_target_: datamodules.homography.HomographyDataModule
root: null                      # folder of photographs (searched recursively); null = skimage's
cache_dir: ${paths.cache_dir}   # features and pair lists land in <cache_dir>/homography/
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
image_size: [640, 480]          # (W, H) of both images of a pair, pixels
num_train_pairs: 300            # training pairs (pair i uses train photo i mod n)
num_val_pairs: 20               # validation pairs
num_test_pairs: 60              # test pairs
train_views: 0                  # 0: each training pair = 2 new images; V >= 2: all V(V-1)/2 pairs of V views of one crop (V extractions)
train_roots: []                 # more photo folders for the train split only (val / test stay those of root)
val_fraction: 0.1               # share of scene groups used for val (when val_photos is null)
test_fraction: 0.2              # share of scene groups used for test (when test_photos is null)
val_photos: null                # explicit val photo stems, e.g. [coffee]; null = the hash rule
test_photos: null               # explicit test photo stems; null = the hash rule
crop_min_scale: 0.6             # image0 is a random crop of 0.6-1 of the largest W:H window
homography:                     # dg_plugin.homography.HomographyConfig
  patch_ratio: 0.85             # side of the starting rectangle in image0 that image1 shows
  scale: [0.85, 1.25]           # (min, max) scale of that rectangle (log-uniform); < 1 zooms in
  rotation_deg: 20.0            # largest in-plane rotation, degrees
  perspective: 0.15             # largest corner jitter, fraction of the rectangle's side
  translation: 0.15             # largest shift of the rectangle, fraction of the image side
photometric:                    # dg_plugin.homography.PhotometricConfig, per image; false = off
  brightness: 0.2               # largest additive change, fraction of the intensity range
  contrast: 0.3                 # largest relative contrast change
  gamma: 1.5                    # gamma log-uniform in [1/gamma, gamma]
  noise_std: 8.0                # largest Gaussian noise sigma, grey levels
  blur_probability: 0.3         # chance of a Gaussian blur
  blur_sigma: 1.5               # largest blur sigma, pixels
match_px: 3.0                   # nearest keypoint this close to the projection (mutual): a match
unmatchable_px: 5.0             # no keypoint this close, or outside the other image: -1
seed: 0                         # seeds the pairs (per split and index) and the training shuffle
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
