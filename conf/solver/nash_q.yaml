# Tabular Nash-Q (minimax-Q), model-free, vectorised over `batch` environments.
name: nash_q
objective: null           # null: game.objective | average (RVI: c + V(s') - V(0)) | discounted (c + eta V(s') - V(0)) | discounted_plain
eta: null                 # must be null or game.eta: the learned pair is judged under game.eta
algorithm: auto           # auto (variance_reduced for objective=average on one plant, else online) | variance_reduced | online
steps: null               # env-steps budget; null: until solver.time_limit if one is set, else 3e8 (about 15 s on 2 cores; online: 30-40 s)
batch: 100000             # parallel environments (online; so are omega .. level_fraction)
omega: 0.7                # step size 1 / n^omega per (state, joint action)
eps_start: 0.2            # uniform exploration, decaying linearly (GLIE) ...
eps_end: 0.01
eps_decay_steps: 200000000
reset_prob: 0.1           # exploring restarts: reach the rarely visited deep holding times
level_fraction: 0.0       # opt-in (0: off; 0.125 in the large-N benchmark): share of the batch that plays the learned pair unexplored, measuring the average-cost level (objective=average)
seed: 0
eval_every: 10000000      # env steps between exact NashConv evaluations (TensorBoard)
eval_every_s: 5           # seconds between evaluations too, whatever the steps (> 0; TensorBoard)
checkpoint_every: 100000000
time_limit: null          # seconds of the run, set-up to final checkpoint (docs/training.md), then stop cleanly (stopped: time_limit); null: none
monitor_exact: true       # judge the learned pair by the exact solver at every eval (TensorBoard, summary history)
resume: null              # path of a nash_q checkpoint to continue (same game and settings; steps may grow)
progress: true
