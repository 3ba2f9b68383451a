# Neural minimax-Q (minimax-DQN) built from TorchRL parts. Experimental: see the README's status.
name: minimax_dqn
variant: average        # average (RVI) | discounted (relative form, eta) | double (online picks, target scores)
eta: null               # discount for variant=discounted; null: game.eta
steps: 20000000         # env steps (all parallel environments)
n_envs: 2048
buffer_size: 1000000
batch_size: 4096
updates_per_iter: 1     # gradient steps per batched environment step
lr: 0.001
hidden: 128
depth: 3
fourier: 12             # Fourier features of log(1 + tau)
tau_target: 0.01        # SoftUpdate rate of the target network
eps_start: 0.3
eps_end: 0.02
eps_decay_steps: 10000000
reset_prob: 0.05        # exploring restarts
buckets: 48             # log-spaced holding-time buckets of the target normalisation
stats_rate: 0.01
warmup_steps: 100000
policy_every: 10
grad_clip: 10.0
seed: 0
eval_every: 1000000     # env steps between exact NashConv evaluations
checkpoint_every: 10000000
checkpoint_buffer: true # include the replay buffer in checkpoints (exact resume)
resume: null
progress: true
