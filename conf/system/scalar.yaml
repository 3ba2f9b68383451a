# An unstable scalar plant, rho(A) = 1.1: condition (20) needs lam_a > 0.1736.
name: scalar
A: [[1.1]]
B: [[1.0]]
C: [[1.0]]
Q: [[1.0]]
R: [[0.5]]
W: [[1.0]]
U: [[0.1]]
P0: null
