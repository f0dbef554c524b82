# Bring your own recording: a rectified stereo (or monocular + depth) sequence in the folder
# layout of docs/datasets.md (images/left|right, times.txt, TUM trajectory.txt, calib.yaml,
# optional depth/ and masks/). data.root is one sequence folder or a folder of them.
#   python train.py data=folder data.root=/data/my_drives data.test_sequences=[drive_07]
_target_: datamodules.folder.FolderDataModule
root: null                      # a sequence folder, or a folder of sequence folders
cache_dir: ${paths.cache_dir}   # labels land in <cache_dir>/folder/
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
train_sequences: null           # sequence folder names or patterns; null = all not val/test
val_sequences: []               # validation sequences
test_sequences: []              # test sequences (the in-the-wild evaluation)
pose_tolerance: 0.005           # largest |t_image - t_pose| of a matched pose, seconds
depth: sgbm                     # sgbm (needs images/right) | file (depth/<stem>.npy|png)
max_frames: null                # keep the first N frames of each sequence (null = all)
frame_step: 1                   # keep every n-th frame
stride: 10                      # s: frames between candidate second images of a temporal pair
min_covisible: 10               # c: co-visible points a temporal pair needs
max_dt: null                    # largest t1 - t0 of a temporal pair, seconds (null: no bound)
max_temporal_pairs: null        # cap on temporal pairs per sequence (evenly spread), null = all
stereo_fraction: 0.25           # share of stereo pairs (dt = 0); 0 none, 1 stereo only
match_px: 3.0                   # a projection this close to a keypoint makes a match, pixels
unmatchable_px: 50.0            # no keypoint this close to the projection: non-matchable, pixels
interpolation: nearest          # depth lookup at keypoints: nearest | bilinear
label_workers: 0                # processes for labelling (0 = in the main process)
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
seed: 0                         # seeds the training shuffle
