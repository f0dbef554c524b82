# Multi-process data parallel with Lightning's DDP (gloo on CPU, nccl on GPU).
defaults:
  - default
strategy: ddp
accelerator: cpu                # gpu for GPUs
devices: 2                      # processes (or GPUs) per node
num_nodes: 1                    # nodes; SLURM and torchelastic are detected by Lightning
sync_batchnorm: false
