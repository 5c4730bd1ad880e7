# A motor whose drive force is linear in the throttle command (0.008 N per us above trim and
# dead band, 3.2 N at full throttle on the dcsc rover), in place of the wheel-slip force: no
# braking at zero throttle (the rover coasts). With the drivetrain fall-off it is the
# (a - b v)(u - u0) motor of small electric cars.
effects:
  motor_force: {gain_n_per_unit: 0.008}
  drivetrain: {lag_s: 0.0, v_free_mps: 1.2}
