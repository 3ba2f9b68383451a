# Multi-level attacks, two transmission powers (footnote 1): 3 controller x 3 attacker actions.
defaults:
  - paper
  - _self_
name: multilevel
success: [[0.0, 0.0, 0.0], [0.9, 0.6, 0.35], [0.98, 0.8, 0.6]]
cost_controller: [0.0, 1000.0, 2500.0]
cost_attacker: [0.0, 800.0, 2000.0]
