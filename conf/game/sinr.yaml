# A power game (SINR model): the sensor picks a transmission power, the jammer a jamming power.
# A packet of `bits` BPSK bits arrives with probability
#   (1 - Qf(sqrt(2 tx_power[i] / (jam_power[j] + noise))))^bits,   Qf(x) = erfc(x / sqrt(2)) / 2,
# (0 when tx_power[i] = 0). Each unit of power costs tx_price (sensor) or jam_price (jammer).
defaults:
  - paper
  - _self_
name: sinr
tx_power: [0.0, 1.0, 2.0, 4.0]   # first entry 0 = idle; strictly increasing
jam_power: [0.0, 1.0, 3.0]       # first entry 0 = no attack; strictly increasing
noise: 1.0                       # sigma^2 > 0
bits: 8                          # packet length L >= 1
tx_price: 400.0                  # cost per unit of transmission power (>= 0)
jam_price: 400.0                 # cost per unit of jamming power (>= 0)
