# Weights & Biases. Runs offline unless WANDB_API_KEY is set; sync later with `wandb sync`.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: dg_plugin            # wandb project name
  name: ${task_name}-${hydra:runtime.choices.model}-${hydra:runtime.choices.data}
  offline: ${dg.env_missing:WANDB_API_KEY}  # true when no API key is configured
  log_model: false              # upload checkpoints as artifacts (online only)
  tags: ${tags}
