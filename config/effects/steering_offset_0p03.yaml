# Live-diagnosis drill: the "real rover" steers 0.03 rad off centre, nothing else (contracts section 3).
effects:
  steering_offset: {offset_rad: 0.03}
