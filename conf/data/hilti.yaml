# Hilti-Oxford 2022 ROS1 bags (Alphasense front stereo pair, mono8 720x540), rectified with
# OpenCV's fisheye model from a Kalibr camchain, poses from a TUM file; paper stride s = 13.
#   python train.py data=hilti data.root=/data/hilti2022 data.test_sequences=[exp21_*]
_target_: datamodules.hilti.HiltiDataModule
root: null                      # folder with <name>.bag, <name>_imu.txt and camchain.yaml
cache_dir: ${paths.cache_dir}   # rectified frames and labels land in <cache_dir>/hilti/
features: ${features}           # the extractor config (conf/features/<name>.yaml)
descriptor_dim: ${features.descriptor_dim}  # descriptor size; the models' input_dim follows it
topics: [/alphasense/cam0/image_raw, /alphasense/cam1/image_raw]  # left, right image topics
camchain: camchain.yaml         # Kalibr camchain, relative to root (or absolute)
trajectory: "{name}_imu.txt"    # TUM trajectory file per bag, relative to root
poses_frame: imu                # trajectory frame: imu (Hilti ground truth) | cam0 (raw left)
pose_tolerance: 0.005           # largest |t_image - t_pose| of a matched pose, seconds
sync_tolerance: 0.001           # largest |t_cam0 - t_cam1| of a stereo pair, seconds
balance: 0.0                    # fisheye rectification: 0 crops to valid pixels, 1 keeps all
train_sequences: null           # bag stems (or fnmatch patterns); null = all not val/test
val_sequences: []               # validation bags
test_sequences: []              # test bags
max_frames: null                # keep the first N frames of each bag (null = all)
frame_step: 1                   # keep every n-th frame
stride: 13                      # s: frames between candidate second images of a temporal pair
min_covisible: 10               # c: co-visible points a temporal pair needs
max_dt: null                    # largest t1 - t0 of a temporal pair, seconds (null: no bound)
max_temporal_pairs: null        # cap on temporal pairs per bag (evenly spread), null = all
stereo_fraction: 0.25           # share of stereo pairs (dt = 0); 0 none, 1 stereo only
depth: sgbm                     # depth of the labels: sgbm on the rectified pair
match_px: 3.0                   # a projection this close to a keypoint makes a match, pixels
unmatchable_px: 50.0            # no keypoint this close to the projection: non-matchable, pixels
interpolation: nearest          # depth lookup at keypoints: nearest | bilinear
label_workers: 0                # processes for labelling (0 = in the main process)
batch_size: 8                   # pairs per batch
num_workers: 0                  # DataLoader worker processes
pin_memory: false               # pin batches in memory (GPU training)
seed: 0                         # seeds the training shuffle
