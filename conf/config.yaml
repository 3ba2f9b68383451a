# dosrl: python -m dosrl [group=option ...] [key=value ...]
defaults:
  - system: paper
  - game: paper
  - solver: exact
  - _self_

seed: 0
device: cpu
# torch CPU threads for this job (null: torch's default)
threads: null
# Name of the policy checkpoint written into the run directory.
checkpoint_name: policy.pt
# After solving, score the saved policy by Monte Carlo into eval.json (keys as eval.* of
# conf/evaluate.yaml, e.g. {env: scheduling, T: 1000000}); null: no evaluation.
post_eval: null
# Skip a job whose run directory already holds a complete run of the same config.
skip_existing: false
