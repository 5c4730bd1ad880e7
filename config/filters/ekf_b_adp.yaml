# The thesis proposal (Alg. 3) with the closed-loop parameters of thesis Table 6.2.
filter:
  name: ekf_b_adp
  params:
    model: rc_kinematic
    Q: 1.0e-3
    R: 1.0e-3
    alpha0: 10.0
    beta0: 4.83
    nu0: 3.0
    i: 2.0
    threshold: 0.5
