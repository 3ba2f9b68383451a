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
  method: fused      # fused (one draw per step, fast) | kernel (the environments' step kernels)
  q_learning:        # eval.attacker=q_learning: the attacker learns its reply by RVI Q-learning
    steps: 50000000
    batch: 100000
    omega: 0.7
    eps_start: 0.2
    eps_end: 0.01
    eps_decay_steps: 30000000
    reset_prob: 0.1
    seed: 0
