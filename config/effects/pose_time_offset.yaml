# The pose stream is stamped 40 ms late relative to the commands (a mocap clock offset); the
# vehicle itself reacts on time.
effects:
  pose_time_offset: {pose_lag_s: 0.04}
