# Model-based equilibrium (ground truth): strategy iteration on the Shapley operator.
name: exact
tol: 1.0e-11
max_iter: 500
