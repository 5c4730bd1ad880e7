# A viscous longitudinal friction of 3 N s/m against the motion (1.5 N at 0.5 m/s), beside the
# nominal quadratic drag: the friction of a drivetrain and tyres that grows with speed from 0.
effects:
  viscous_friction: {coeff_n_s_per_m: 3.0}
