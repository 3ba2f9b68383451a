# dosrl: python -m dosrl [group=option ...] [key=value ...]
defaults:
  - system: paper
  - game: paper
  - solver: exact
  - override hydra/job_logging: dosrl   # INFO to the run's dosrl.log, warnings to the console
  - _self_

seed: 0
device: cpu
# torch and BLAS threads of this job: auto (one per job, the fastest on a shared machine;
# docs/configuration.md, "Threads"), an integer, or null (torch's default: one per core)
threads: auto
# Name of the policy checkpoint written into the run directory.
checkpoint_name: policy.pt
# After solving, score the saved policy by Monte Carlo into eval.json (keys as eval.* of
# conf/evaluate.yaml, e.g. {env: scheduling, T: 1000000}); null: no evaluation.
post_eval: null
# Skip a job whose run directory already holds a complete run of the same config.
skip_existing: false

hydra:
  job:
    name: dosrl
    chdir: false
  help:
    app_name: dosrl
    header: |-
      dosrl: the control-and-scheduling game under denial-of-service attacks (Lu & Quevedo).
      Solves the separated game G^N exactly or learns it, and writes summary.json and a policy
      checkpoint (policy.pt) into the run directory (outputs/DATE/TIME, or hydra.run.dir=...).

        dosrl [group=option ...] [key=value ...]        (the same as: python -m dosrl ...)
        dosrl -m key=v1,v2                              a multirun sweep, one job per value
    footer: |-
      Scoring a checkpoint by Monte Carlo: dosrl-evaluate checkpoint=PATH (the same as dosrl evaluate ...
      and python -m dosrl.evaluate ...; --help there). dosrl --version: the versions of dosrl and torch.
      A key or an option that does not exist is refused (exit 2); +key adds keys only below a null slot
      (+post_eval.T=1000000), ++key sets a key some job of a sweep has. Docs: docs/configuration.md (every key), docs/model.md.
    template: |-
      ${hydra.help.header}

      == Config groups (group=option; each option is a file conf/<group>/<option>.yaml) ==
      ${dosrl_help:groups}

      == Main keys ==
        system.A, system.B, system.C     plant x+ = A x + B u + w, y = C x + v (lists of lists)
        system.Q, system.R               covariances of w and v (symmetric positive definite)
        system.W, system.U               LQG weights of x and u; system.P0: initial covariance (finite horizon)
        game.lam, game.lam_a             packet success without / under attack (lam_a < lam, both in [0, 1])
        game.c_s, game.c_a               cost of a transmission / of an attack (>= 0)
        game.N                           truncation: holding times 0..N-1, the tail aggregated in N-1
        game.objective                   average (J~, default) | discounted (game.eta) | finite (game.horizon)
        game.force_last                  force (transmit, attack) at N-1 as in the paper (eq. prob_Q)
        game.success, game.cost_controller, game.cost_attacker   general m x n form (multi-level games)
        solver.steps, solver.time_limit  learners: env-step budget, and seconds (null: no limit)
        solver.resume                    learners: continue a checkpoint (same game and settings)
        solver.monitor_exact             learners: judge the pair by the exact solver while training
        seed, device, threads            random seed, cpu | cuda, torch and BLAS threads (auto: one per job)
        post_eval                        score the result by Monte Carlo into eval.json, e.g. 'post_eval={T: 1000000}'
        skip_existing                    skip a job whose run directory already holds this config's results

      == Current config (override any key: key=value) ==
      $CONFIG
      ${hydra.help.footer}
