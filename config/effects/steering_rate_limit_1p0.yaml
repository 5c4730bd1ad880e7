# Live-diagnosis drill: the "real rover" steering servo slews at most 1.0 rad/s (contracts section 3).
effects:
  steering_rate_limit: {rate_rad_s: 1.0}
