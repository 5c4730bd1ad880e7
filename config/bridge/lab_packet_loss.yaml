# The thesis lab (5.2.3): Gaussian noise and 1.5 s packet losses, plus a 20 ms transport delay
# and a 60 Hz output rate, on the SITL truth.
bridge:
  source: sitl
  rovers:
    - name: rover1
  disturbance:
    name: lab_packet_loss
    noise_var: [1.0e-3, 1.0e-3, 1.0e-3]
    loss_prob: 0.01
    loss_prob_rate_hz: 10.0
    loss_duration_s: 1.5
    latency_s: 0.02
    rate_hz: 60.0
  metadata: receive_only
