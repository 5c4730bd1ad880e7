# A steering servo and linkage that turn further one way: tanh-saturating left and right limits
# and a trim offset ahead of the map (contracts section 3, docs/MODEL.md).
effects:
  steering_asymmetric: {delta_left_max_rad: 0.22, delta_right_max_rad: 0.30, trim_offset_rad: -0.01}
