# A marginally stable scalar plant, rho(A) = 1, for long truncations (pair it with game=lossy).
# tr(M f^tau(Pbar)) grows only linearly in tau, so long truncations (large N) stay representable.
name: integrator
A: [[1.0]]
B: [[1.0]]
C: [[1.0]]
Q: [[1.0]]
R: [[1.0]]
W: [[1.0]]
U: [[1.0]]
P0: null
