# Magic-formula lateral tyres on both axles: peak friction coefficients on the static axle
# loads, shape factor C and curvature factor E; the slope at zero slip stays C_alpha.
effects:
  tire_pacejka: {mu_front: 0.02, mu_rear: 0.025, shape_c: 1.3, curvature_e: 0.0}
