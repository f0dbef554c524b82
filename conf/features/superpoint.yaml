# SuperPoint (MagicLeap layout), 256-d descriptors; weights are read from a local file, never
# downloaded. Passed to dg_plugin.features.extract(features=name, ...).
name: superpoint        # extractor: sift | superpoint
max_keypoints: 1024     # strongest keypoints kept per image
weights: ${paths.root_dir}/weights/superpoint_v1.pth  # local .pth / .safetensors (required)
device: cpu             # where the network runs: cpu | cuda
descriptor_dim: 256     # descriptor size (fixed by the extractor); models read it via data.descriptor_dim
