# Starting guesses for the DART JetRacer (normalized commands), used by the diagnosis when the
# project's dart_jetracer profile is absent. Mass and geometry from the DART README (1.58 kg,
# wheelbase 0.1735 m, 0.847 kg on the front axle -> CoG 0.093 m ahead of the rear axle); the
# seven identified parameters are rough guesses from the logs (speed vs throttle, curvature vs
# steering); the fit moves them within x/÷5.
vehicle:
  name: dart_jetracer_guess
  input_units: normalized
  m: 1.58
  C_alpha: 20.0
  C_sigma: 9.0
  mu: 0.5
  K_delta: 0.3
  K_omega: 340.0
  tau_delta: 0.02
  tau_omega: 0.3
  l_f: 0.0805
  l_r: 0.093
  r_wheel: 0.0325
  steer_trim: 0.0
  throttle_trim: 0.0
  steer_sign: 1          # positive normalized steering turns left in these logs (checked on the yaw rate)
  steer_min: -1.0
  steer_max: 1.0
  throttle_min: -1.0
  throttle_max: 1.0
