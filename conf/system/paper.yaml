# Section 5 of the paper: rho(A) = 1.2, so condition (20) needs lam_a > 0.3056.
name: paper
A: [[1.2, 1.0], [0.0, 1.0]]
B: [[1.0], [2.0]]
C: [[1.0, 1.0]]
Q: [[1.0, 0.0], [0.0, 1.0]]
R: [[1.0]]
W: [[1.0, 0.0], [0.0, 1.0]]
U: [[1.0]]
# Covariance of the estimate the controller holds at the start (finite horizon only);
# null: the Kalman filter is in steady state (P^s = Pbar).
P0: null
