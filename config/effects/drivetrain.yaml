# An ESC and motor that follow the throttle with a 0.1 s lag and lose their driving force
# towards 0.8 m/s (back-EMF-like).
effects:
  drivetrain: {lag_s: 0.1, v_free_mps: 0.8}
