# dosrl: python -m dosrl [group=option ...] [key=value ...]
defaults:
  - system: paper
  - game: paper
  - solver: exact
  - _self_

seed: 0
device: cpu
# Name of the policy checkpoint written into the run directory.
checkpoint_name: policy.pt
