# The paper's separated game G^N (Section 5), with lam_a = 0.4 as the default attack level.
name: paper
lam: 0.95          # success probability without attack
lam_a: 0.4         # success probability under attack (< lam)
c_s: 2000.0        # cost of a transmission
c_a: 2000.0        # cost of an attack
N: 50              # truncation: states 0..N-1, the tail aggregated in N-1
eta: 0.99999999    # discount factor 1 - 1e-8 (objective=discounted)
objective: average # average (J~, eq. obja) | discounted (eta) | finite (horizon steps, Theorem 1)
horizon: 1000      # K for objective=finite
force_last: true   # the paper's forced (nu, a) = (1, 1) at N-1 (eq. prob_Q)
# General form (footnote 1): success[i][j] for controller action i and attacker action j,
# with one cost per action; null -> the 2x2 game from lam, lam_a, c_s, c_a.
success: null
cost_controller: null
cost_attacker: null
# A power game (conf/game/sinr.yaml): lists of powers, the first 0; null -> no power game.
tx_power: null
jam_power: null
noise: null        # sigma^2 > 0 (power game)
bits: null         # packet length >= 1 (power game)
tx_price: 0.0      # cost per unit of transmission power
jam_price: 0.0     # cost per unit of jamming power
