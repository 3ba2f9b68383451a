# Approximate dynamic programming on a network game's own model, for large K (docs/adp.md).
# Per-link and pairwise value tables, exact Bellman targets at sampled states, stage games in
# marginal form.
name: adp
iterations: 40            # relative value iterations (1..100000)
samples: 5000             # states whose targets are computed per iteration (10..1e7)
steps: 5                  # simulated steps per chain per iteration (1..1000)
exploration: 0.2          # uniform share of the samples, [0, 1)
ridge: 1.0e-04            # towards the previous tables, (0, 1e6]
step_size: 0.5            # tables <- (1 - a) old + a fitted, (0, 1]
pairwise: auto            # pair tables (stage games over the subset lists); false: per-link only; auto: true where those fit
relative_weights: true    # fit relative errors (weights / squared state cost)
time_limit: null          # seconds for the iterations (> 0); null: all iterations
seed: 0                   # >= 0
exact_check: true         # exact NashConv and Odoni bounds where the product space or quotient fits
odoni_sweeps: 50          # value-iteration sweeps tightening the Odoni bounds (0..100000)
best_response_iterations: 30   # adp_best_response's iterations beyond the exact sizes (1..100000)
lower_bound_steps: 50000   # beyond the exact sizes: Monte Carlo steps per value of the lower bound (0: none)
value_class: auto         # links | ranks | auto (ranks where a group has two links and the stage games enumerate)
