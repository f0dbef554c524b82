# OpenCV SIFT with RootSIFT descriptors: 128-d (matchers with another width need
# `model.matcher_conf.input_dim=128`). Passed to dg_plugin.features.extract(features=name, ...).
name: sift              # extractor: sift | superpoint
max_keypoints: 512      # strongest keypoints kept per image (CPU-sized; 1024-2048 on a GPU)
root_sift: true         # L1-normalise and square-root the descriptors
