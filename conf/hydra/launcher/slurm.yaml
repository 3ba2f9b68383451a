# SLURM through hydra-submitit-launcher: python -m dosrl +experiment=paper_sweep hydra/launcher=slurm
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
partition: null
array_parallelism: 64
