run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  # Relative to the launch folder (= paths.root_dir): the sweeper resolves this before Hydra's
  # runtime config exists, so ${paths.log_dir} (which needs ${hydra:runtime.cwd}) cannot be used.
  dir: logs/${task_name}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra.job.num}_${hydra.runtime.choices.model}
job:
  chdir: false
callbacks:
  comparison:                   # after a multirun: comparison.md/.csv and plots in hydra.sweep.dir
    _target_: callbacks.comparison.ComparisonTable
    title: null                 # heading of comparison.md
