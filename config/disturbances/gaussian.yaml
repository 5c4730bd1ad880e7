# Thesis 5.2.1: additive Gaussian noise, R = 1e-3 I (m^2, m^2, rad^2).
disturbance:
  name: gaussian
  noise_var: [1.0e-3, 1.0e-3, 1.0e-3]
