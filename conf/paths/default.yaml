root_dir: ${hydra:runtime.cwd}  # the folder train.py was started from
data_dir: ${paths.root_dir}/data  # datasets and label caches
cache_dir: ${paths.root_dir}/.cache  # rendered sequences, features and labels (data=street)
log_dir: ${paths.root_dir}/logs   # every run writes below this folder
output_dir: ${hydra:runtime.output_dir}  # this run's folder (set by hydra.run.dir / sweep)
