# Pure pursuit (thesis 2.4.1), rear-axle control point. Table 6.2 uses lookahead_m 0.1; that is
# shorter than the CoG-rear axle distance (0.11 m) and saturates the steering on noisy
# estimates (see `rover-gcs bench tracking`); 0.5 m (Table 6.1's pick) is the robust choice.
# Geometry (l_r_m, wheelbase_m, delta_max_rad) comes from the vehicle profile unless given.
controller:
  name: pure_pursuit
  params:
    lookahead_m: 0.5
    v_ref_mps: 0.4
