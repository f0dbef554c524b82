# OpenCV SIFT with RootSIFT descriptors, 128-d. Passed to dg_plugin.features.extract(features=name,
# ...) without `descriptor_dim`, which the data config exposes and the models' input_dim follows.
name: sift              # extractor: sift | superpoint
max_keypoints: 512      # strongest keypoints kept per image (CPU-sized; 1024-2048 on a GPU)
root_sift: true         # L1-normalise and square-root the descriptors
descriptor_dim: 128     # descriptor size (fixed by the extractor); models read it via data.descriptor_dim
