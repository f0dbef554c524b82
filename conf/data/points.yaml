# Synthetic two-view pairs: static points, moving and parked rigid objects, exact labels.
_target_: datamodules.points.PointsDataModule
num_train: 2000         # training pairs (generated on the fly, deterministic per seed)
num_val: 100            # validation pairs
num_test: 200           # test pairs
batch_size: 8           # pairs per batch
num_workers: 0          # DataLoader worker processes
seed: 0                 # base seed of the pairs and of the training shuffle
descriptor_dim: 256     # descriptor dimension
num_points: 300         # mean 3D points per scene (about the keypoints per image)
image_size: [640, 480]  # (W, H) in pixels
focal_length: 500.0     # pixels
stereo_fraction: 0.25   # share of stereo pairs (t0 == t1, nothing moves)
pixel_noise: 0.75       # keypoint noise std, pixels
descriptor_noise: 1.6   # per-observation descriptor noise norm; ~2.0 gives MNN precision ~0.83
extra_fraction: 0.2     # random unmatched keypoints per image, share of visible ones
num_moving_objects: [1, 4]  # (low, high) objects that drive between t0 and t1
num_parked_objects: [1, 3]  # (low, high) identical-looking objects that stay put
dt_range: [0.05, 0.3]   # t1 - t0 of temporal pairs, seconds
cache: false            # keep generated pairs in memory after the first epoch
