# A Coulomb-like rolling friction of 1.5 N against the motion once the vehicle moves (a
# smoothed sign over about 0.1 m/s).
effects:
  rolling_friction: {force_n: 1.5}
