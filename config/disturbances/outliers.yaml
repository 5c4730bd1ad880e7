# Thesis 5.2.2: Gaussian noise plus 5 % outliers drawn from N(0, R_c), R_c = 0.1 I (the
# identified-model scale of Table 5.5; the kinematic dataset of Table 5.2 uses 10 I).
disturbance:
  name: outliers
  noise_var: [1.0e-3, 1.0e-3, 1.0e-3]
  outlier_prob: 0.05
  outlier_var: [0.1, 0.1, 0.1]
