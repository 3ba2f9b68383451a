# @package _global_
# The paper's Section 5: lam_a = 0.30..0.90, exact and Nash-Q, each scored by Monte Carlo.
# The 13 points of lam_a, each checkpoint scored with T = 1e6 (eval.json beside summary.json).
#
#   python -m dosrl +experiment=paper_sweep                          # local, one job per core (joblib)
#   python -m dosrl +experiment=paper_sweep hydra/launcher=submitit_local
#   python -m dosrl +experiment=paper_sweep hydra/launcher=slurm     # a SLURM cluster
#
# Rerunning skips every job whose directory already holds a complete run of the same config.
defaults:
  - override /hydra/launcher: joblib

post_eval:
  env: scheduling
  T: 1000000
  batch: 10000
  seed: 0
  method: auto       # importance sampling where the heavy tail makes the plain estimator unreliable
skip_existing: true
threads: 1           # one torch thread per job: the launcher runs jobs side by side
solver:
  steps: 200000000   # Nash-Q's budget per point (ignored by the exact solver)
  algorithm: online  # the paper's learner (online Nash-Q), with which the figures in docs/ were made
  progress: false

hydra:
  mode: MULTIRUN
  sweep:
    dir: multirun/paper_sweep
    subdir: ${solver.name}/lam_a=${game.lam_a}
  sweeper:
    params:
      game.lam_a: 0.30,0.35,0.40,0.45,0.50,0.55,0.60,0.65,0.70,0.75,0.80,0.85,0.90
      solver: exact,nash_q
