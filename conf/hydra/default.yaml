run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra.job.num}_${hydra.runtime.choices.model}
job:
  chdir: false
callbacks:
  comparison:                   # after a multirun: comparison.md/.csv and plots in hydra.sweep.dir
    _target_: callbacks.comparison.ComparisonTable
    title: null                 # heading of comparison.md
