# python -m dosrl.evaluate checkpoint=PATH | policy=threshold|random [eval.* ...]
defaults:
  - config
  - policy: null
  - _self_

checkpoint: null     # a policy.pt written by python -m dosrl
eval:
  env: scheduling    # scheduling (G^N) | closed_loop (plant, filter, channel, LQG controller)
  T: 1000000         # measured steps, spread over eval.batch parallel environments
  batch: 10000
  seed: 0
  attacker: policy   # policy | best_response (exact, to the controller's policy) | q_learning
  burn_in: null      # null: 0 for scheduling (stationary start), 200 for closed_loop
  method: auto       # auto (importance where the plain estimator's tails are unreliable, else fused) | importance
                     # (regenerative, channel tilted, cycles weighted by their likelihood ratio) | fused (one draw
                     # per step, fast) | kernel (the environments' step kernels)
  tilt: null         # eval.method=importance/auto: arrival probabilities scaled by this, in (0, 1]; null: the tilt
                     # minimising the estimator's exact variance
  out: null          # a file path for eval.json (relative: to where the command runs); null: eval.json beside the
                     # checkpoint (the latest evaluation of it). A copy always goes into the run directory.
  q_learning:        # eval.attacker=q_learning: the attacker learns its reply by RVI Q-learning
    steps: 50000000
    batch: 100000
    omega: 0.7
    eps_start: 0.2
    eps_end: 0.01
    eps_decay_steps: 30000000
    reset_prob: 0.1
    seed: 0

hydra:
  job:
    name: dosrl.evaluate
  help:
    app_name: dosrl.evaluate
    header: |-
      dosrl.evaluate: score a policy pair by Monte Carlo on either environment, beside its exact prediction.

        dosrl-evaluate checkpoint=PATH [eval.env=closed_loop] [eval.T=1000000]
        dosrl-evaluate policy=threshold policy.controller=3 policy.attacker=5
        dosrl-evaluate policy=random eval.attacker=best_response
      (the same as dosrl evaluate ... and python -m dosrl.evaluate ...)
    template: |-
      ${hydra.help.header}

      == Main keys ==
        checkpoint        a policy.pt written by python -m dosrl (scored on its own game; system.*/game.* move it)
        policy            threshold (policy.controller, policy.attacker: thresholds) | random
        eval.env          scheduling (the game G^N) | closed_loop (plant, Kalman filter, channel, LQG controller)
        eval.T            measured steps, spread over eval.batch parallel environments
        eval.attacker     policy | best_response (exact) | q_learning (the attacker learns its reply)
        eval.method       auto (default: importance where the heavy tail makes plain simulation unreliable)
                          | importance (regenerative, tilted channel) | fused (one draw per step) | kernel
        eval.tilt         importance sampling's arrival-probability scale in (0, 1]; null: chosen exactly
        eval.burn_in      steps discarded first (null: 0 for scheduling, 200 for closed_loop)
        eval.out          a file path for eval.json (null: eval.json beside the checkpoint)
      Writes eval.json into the run directory, and at eval.out or beside the checkpoint. The report ends with the
      verdict: the exact prediction within 3 standard errors of the estimate or not, and how the s.e. was estimated.

      == Current config ==
      $CONFIG
