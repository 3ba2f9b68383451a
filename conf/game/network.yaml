# A network of K plants: K sensors share one channel and one jammer (docs/networks.md).
# The state is the vector of holding times (tau_1, ..., tau_K), N^K states in row-major order.
name: network
# One entry per plant: null (a copy of the top-level system) or a dict of system keys (A, B, C,
# Q, R, W, U) that replace the top-level system's.
plants: [null, null]
lam: 0.95          # success without attack: a number (every link) or a list of K
lam_a: 0.4         # success under attack (< lam, per link)
c_s: 2000.0        # cost of a transmission, per link
c_a: 2000.0        # cost of jamming a link
N: 50              # truncation of every link's holding time
max_tx: 1          # channel capacity: at most this many sensors transmit per step (1..K)
max_jam: 1         # the jammer attacks at most this many links per step (1..K)
objective: average # average (J~) | discounted (eta)
eta: 0.99999999
# auto: the exact solver works on sorted holding times within each group of identical links (same
# plant, lam, lam_a, c_s, c_a), exact for the symmetric equilibrium; on: the same, refusing links
# that differ; off: the product space. docs/networks.md, "The symmetric quotient".
symmetry: auto
