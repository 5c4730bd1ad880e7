# Thesis 5.2.3 / Table 5.1: Gaussian noise plus packet loss, a loss starting with probability
# 1 % per sample at the thesis's 10 Hz (rescaled to the actual rate), lasting 1.5 s, ended by the
# stale stored frame delivered with the reconnection stamp.
disturbance:
  name: packet_loss
  noise_var: [1.0e-3, 1.0e-3, 1.0e-3]
  loss_prob: 0.01
  loss_prob_rate_hz: 10.0
  loss_duration_s: 1.5
