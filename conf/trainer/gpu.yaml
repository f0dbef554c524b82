defaults:
  - default
accelerator: gpu
devices: 1                      # GPUs per node
