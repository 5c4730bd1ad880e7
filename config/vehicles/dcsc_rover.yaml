# DCSC RC rover, thesis Table 4.1 (identified on steering data) and Table 5.5 (l_r).
# Units: kg, N/rad, N per unit slip, kg/m, rad/us, rad/s/us, s, m, us.
vehicle:
  name: dcsc_rover
  input_units: pwm
  m: 3.70492            # weighed; fixed in sysid
  I_z: null             # not in the thesis: defaults to m*l_f*l_r = 0.0902 kg m^2 (assumption)
  C_alpha: 5.10405      # lateral tyre stiffness, front = rear (N/rad)
  C_sigma: 2.3854       # longitudinal slip stiffness (N)
  mu: 9.96977           # quadratic drag (kg/m): F = mu*vx*|vx|
  K_delta: 0.000812959  # steering gain (rad/us)
  K_omega: 0.164756     # throttle gain (rad/s per us), "K_sigma" in Table 4.1
  tau_delta: 0.00128383 # steering time constant (s)
  tau_omega: 0.928954   # wheel-speed time constant (s), "tau_sigma" in Table 4.1
  l_f: 0.2214           # CoG to front axle (m)
  l_r: 0.11             # CoG to rear axle (m), Table 5.5
  r_wheel: 0.056        # wheel radius (m)
  steer_trim: 1500
  throttle_trim: 1500
  steer_sign: -1        # ArduPilot: steering PWM above trim steers right
  steer_min: 1100
  steer_max: 1900
  throttle_min: 1100
  throttle_max: 1900
