_target_: lightning.pytorch.trainer.Trainer
default_root_dir: ${paths.output_dir}
min_epochs: 1
max_epochs: 3                   # training length in epochs (3 x 250 steps on points: ~10 min on 2 CPU cores)
max_steps: -1                   # or a step budget (-1: none)
accelerator: cpu                # cpu | gpu | auto
devices: 1
precision: 32-true              # e.g. 16-mixed on a GPU
check_val_every_n_epoch: 1
log_every_n_steps: 10
gradient_clip_val: null         # clip gradients by norm, e.g. 1.0
deterministic: false            # bit-exact reproducible runs (slower)
enable_model_summary: false
