# Hidden "real rover" effects for `rover-sitl --effects` (contracts section 3). 0 = off.
effects:
  latency: {delay_s: 0.08}
  steering_rate_limit: {rate_rad_s: 1.2}
  steering_offset: {offset_rad: 0.0}
  throttle_deadband: {deadband_us: 0.0}
  marker_offset: {forward_m: 0.0, left_m: 0.0}
