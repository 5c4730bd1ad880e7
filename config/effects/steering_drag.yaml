# The steered wheels scrub: a longitudinal drag of 5 N per rad of steering angle against the
# motion (1.5 N at 0.3 rad, about the dcsc rover's quadratic drag at 0.4 m/s), none when
# driving straight. The DART authors' "additional velocity drop in curves" is about 6 N/rad on
# their 1.58 kg car.
effects:
  steering_drag: {force_n_per_rad: 5.0}
