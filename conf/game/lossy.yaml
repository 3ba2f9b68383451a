# A lossy, heavily attacked channel, for long holding times (pair it with system=integrator).
# With system=integrator the equilibrium reaches holding times in the hundreds, so the truncation
# N matters into the thousands.
defaults:
  - paper
  - _self_
name: lossy
lam: 0.3
lam_a: 0.01
c_s: 20.0
c_a: 5.0
N: 2000
