# A Coulomb-like rolling friction of 1.5 N and a steering drag (scrub of the steered wheels) of
# 6 N per rad of steering angle, both against the motion once it moves.
effects:
  rolling_friction: {force_n: 1.5}
  steering_drag: {drag_n_per_rad: 6.0}
