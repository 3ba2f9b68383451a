# Fixed thresholds (eq. thres): idle below, transmit / attack from the threshold on.
name: threshold
controller: 3
attacker: 5
