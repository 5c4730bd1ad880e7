# DART "car_1" (TU Delft JetRacer Pro based), for the logs in shared/data/real/dart/.
# Data and the geometry/mass below: github.com/Lorenzo-Lyons/DART (MIT License,
# Copyright (c) 2024 Lorenzo Lyons), values from the authors' dart_dynamic_models.py.
# Commands are normalized: steering -1..1 (positive = left, as the data show: steer_sign +1),
# throttle 0..1 as logged (before the car node's 0.6 gain), times the dead-man switch.
# Units: kg, N/rad, N per unit slip, kg/m, rad per unit, rad/s per unit, s, m.
vehicle:
  name: dart_jetracer
  input_units: normalized
  m: 1.580              # authors' value; fixed in sysid
  I_z: null             # not given: m*l_f*l_r = 0.0118 kg m^2 (assumption)
  l_f: 0.0805           # CoG to front axle: wheelbase 0.1735 * rear-axle share 0.733/1.580
  l_r: 0.0930           # CoG to rear axle: 0.1735 * 0.847/1.580
  r_wheel: 0.0325       # assumption (JetRacer wheel ~65 mm); only r*K_omega is identifiable
  # Initial values for identification (rough; `rover-gcs sysid --profile-guess` starts here).
  C_alpha: 20.0         # lateral tyre stiffness (N/rad)
  C_sigma: 5.0          # slip stiffness (N): about m * 3 m/s^2 of traction
  mu: 0.35              # drag (kg/m): ~3 m/s top speed at full slip force
  K_delta: 0.40         # rad per unit steering (authors' map saturates at ~0.37-0.51 rad)
  K_omega: 80.0         # rad/s per unit throttle (~2.6 m/s at 0.7 with the 0.16 dead band)
  tau_delta: 0.05       # s
  tau_omega: 0.30       # s
  steer_trim: 0.0
  throttle_trim: 0.0
  steer_sign: 1         # positive normalized steering turns left (yaw rate > 0) in the logs
  steer_min: -1.0
  steer_max: 1.0
  throttle_min: -1.0
  throttle_max: 1.0
