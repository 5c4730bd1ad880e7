# The DART authors' own identified values for "car_1", a cross-check for `rover-gcs bench dart`
# (not ground truth). Sources: shared/data/real/dart/README.md (values from the authors'
# DART_dynamic_models/dart_dynamic_models.py, github.com/Lorenzo-Lyons/DART, MIT License,
# Copyright (c) 2024 Lorenzo Lyons) and the sim-to-real issue's list of them.
# Each entry: the authors' value, the catalogue parameter it maps to (EFFECT.PARAM of
# rover_model/effects.py, or nominal.PARAM of the nominal fit), and how it maps; `param: null`
# where nothing the diagnosis fits from pose and commands corresponds.
geometry:                       # the authors' values, for the marker position relative to the CoG
  wheelbase_m: 0.1735
  mass_front_kg: 0.847
  mass_rear_kg: 0.733
  marker_ahead_of_rear_axle_m: 0.115
values:
  - name: throttle dead band
    value: 0.164
    unit: normalized throttle
    param: throttle_deadband.deadband_us
    note: the catalogue's dead band, in the log's normalized units for DART
  - name: rolling friction
    value: 1.27
    unit: N
    param: rolling_friction.force_n
    note: "the authors' a_f (their friction a_f tanh(b_f vx) + c_f vx + d_f vx^2, b_f = 7.67 s/m); the catalogue's Coulomb-like force_n tanh(vx / 0.1 m/s); their linear and quadratic terms go to our nominal drag"
  - name: motor force gain
    value: 25.36
    unit: N per normalized throttle
    param: motor_force.gain_n_per_unit
    note: "the authors' a_m (their motor force (a_m - b_m vx)(u_f - 0.164)); motor_force is fitted only on request (rover-gcs diagnose --effects)"
  - name: motor force fall-off speed
    value: 5.27
    unit: m/s
    param: drivetrain.v_free_mps
    note: "a_m / b_m = 25.36 / 4.815: where the authors' motor force (a_m - b_m vx) reaches 0, the catalogue's max(1 - |vx|/v_free_mps, 0)"
  - name: throttle first-order lag
    value: 0.084
    unit: s
    param: drivetrain.lag_s
  - name: steering dynamics constant
    value: 0.129
    unit: "s (assumed: the authors' constant may be a discrete filter coefficient)"
    param: nominal.tau_delta
  - name: steering limit, smaller side
    value: 0.37
    unit: rad
    param: steering_asymmetric.min_limit_rad
    note: the authors do not say which side; compared with the smaller of delta_left_max_rad, delta_right_max_rad
  - name: steering limit, larger side
    value: 0.51
    unit: rad
    param: steering_asymmetric.max_limit_rad
    note: compared with the larger of delta_left_max_rad, delta_right_max_rad
  - name: steering offset
    value: -0.027
    unit: rad
    param: steering_asymmetric.trim_offset_rad
  - name: symmetric steering saturation
    value: 0.44
    unit: rad
    param: steering_nonlinearity.delta_max_rad
    note: the mean of the authors' two limits, against the symmetric tanh map
  - name: Vicon point forward of the CoG
    value: 0.0220
    unit: m
    param: marker_offset.forward_m
    note: "0.115 m ahead of the rear axle less the CoG's 0.1735 * 0.847 / 1.580 = 0.0930 m (axle loads)"
  - name: Vicon point lateral
    value: -0.01
    unit: m
    param: marker_offset.left_m
  - name: Vicon yaw offset
    value: 0.0077
    unit: rad
    param: null
    note: no catalogue parameter (a constant heading offset of the pose)
  - name: IMU and encoder lag behind Vicon
    value: 0.09
    unit: s
    param: null
    note: the diagnosis reads only the Vicon pose and the commands, not the IMU or encoder streams
