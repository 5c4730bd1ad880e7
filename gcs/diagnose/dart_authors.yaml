# The DART authors' own identified values for "car_1", a cross-check for `rover-gcs bench dart`
# (not ground truth). Sources: shared/data/real/dart/README.md (values from the authors'
# DART_dynamic_models/dart_dynamic_models.py, github.com/Lorenzo-Lyons/DART, MIT License,
# Copyright (c) 2024 Lorenzo Lyons) and the sim-to-real issue's list of them.
# Each entry: the authors' value, the catalogue parameter it maps to (EFFECT.PARAM of
# rover_model/effects.py, or nominal.PARAM of the nominal fit), and how it maps; `param: null`
# where nothing the diagnosis fits from pose and commands corresponds; `measured: NAME` where
# the value is also (or only) measured outside the diagnosis (bench_dart.MEASURED_TEXT says how);
# `effect` the documented effect the value belongs to (an entry without one is an effect of its
# own); `documented: false` where the issue's list of the authors' documented effects (dead band,
# throttle lag, steering dynamics, asymmetric steering map, magic-formula tyres, Vicon reference
# point, on-board stream lag) does not hold the value: shown beside ours, not counted.
values:
  - name: throttle dead band
    value: 0.164
    unit: normalized throttle
    param: throttle_deadband.deadband_us
    measured: drive_deadband
    note: the catalogue's dead band, in the log's normalized units for DART
  - name: rolling friction
    value: 1.27
    unit: N
    param: rolling_friction.force_n
    measured: drive_coulomb
    documented: false
    note: "the authors' a_f (their friction a_f tanh(b_f vx) + c_f vx + d_f vx^2, b_f = 7.67 s/m); the catalogue's Coulomb-like force_n tanh(vx / 0.1 m/s); their linear and quadratic terms go to our nominal drag"
  - name: motor force gain
    value: 25.36
    unit: N per normalized throttle
    param: motor_force.gain_n_per_unit
    measured: drive_gain
    documented: false
    note: "the authors' a_m (their motor force (a_m - b_m vx)(u_f - 0.164)); motor_force is fitted only on request (rover-gcs diagnose --effects)"
  - name: motor force fall-off speed
    value: 5.27
    unit: m/s
    param: drivetrain.v_free_mps
    measured: drive_v_free
    documented: false
    note: "a_m / b_m = 25.36 / 4.815: where the authors' motor force (a_m - b_m vx) reaches 0, the catalogue's max(1 - |vx|/v_free_mps, 0)"
  - name: throttle first-order lag
    value: 0.084
    unit: s
    param: drivetrain.lag_s
    measured: drive_lag
  - name: steering dynamics constant
    value: 0.129
    unit: "s (assumed: the authors' constant may be a discrete filter coefficient)"
    param: nominal.tau_delta
  - name: steering limit, smaller side
    effect: asymmetric steering map
    value: 0.37
    unit: rad
    param: steering_asymmetric.min_limit_rad
    note: the authors do not say which side; compared with the smaller of delta_left_max_rad, delta_right_max_rad
  - name: steering limit, larger side
    effect: asymmetric steering map
    value: 0.51
    unit: rad
    param: steering_asymmetric.max_limit_rad
    note: compared with the larger of delta_left_max_rad, delta_right_max_rad
  - name: steering offset
    effect: asymmetric steering map
    value: -0.0140
    unit: rad
    param: steering_asymmetric.trim_offset_rad
    note: "the authors' c_s = -0.027 is on the command (their L tanh(a (s + c_s))); the catalogue's trim offset is on the angle, c_s times their map's mean slope at zero 0.518 rad per unit (dart_reference.catalogue_effects)"
  - name: symmetric steering saturation
    value: 0.44
    unit: rad
    param: steering_nonlinearity.delta_max_rad
    documented: false
    note: the mean of the authors' two limits, against the symmetric tanh map
  - name: steering-induced drag
    value: 5.95
    unit: N per rad
    param: steering_drag.force_n_per_rad
    documented: false
    note: "the authors' b_stfr (e_stfr + d_stfr (vx - 0.5)) = 5.92 (0.779 + 0.226 (vx - 0.5)) at 1.5 m/s (their 'additional velocity drop in curves', times |delta| above about 0.3 m/s)"
  - name: viscous friction
    value: 0.739
    unit: N s/m
    param: viscous_friction.coeff_n_s_per_m
    documented: false
    note: "the authors' c_f (their linear friction term); their d_f vx^2 = -0.11 vx^2 goes to our nominal drag"
  - name: rear cornering-stiffness bias
    value: 0.148
    unit: "-"
    param: tire_balance.rear_bias
    documented: false
    note: "(C_r - C_f) / (C_r + C_f) of the authors' magic-formula slopes at zero slip, m_axle g D C B: 68.1 N/rad rear, 50.5 N/rad front"
  - name: front tyre peak coefficient
    effect: magic-formula tyres
    value: 0.841
    unit: "-"
    param: tire_pacejka.mu_front
    note: "the authors' -d_t_f (their peak is m_front g d_t_f; ours mu_front on the same static load); their shape factor 0.84, ours fixed at 1.5 in the diagnosis"
  - name: rear tyre peak coefficient
    effect: magic-formula tyres
    value: 0.855
    unit: "-"
    param: tire_pacejka.mu_rear
    note: "the authors' -d_t_r; their shape factor 0.96"
  - name: Vicon point ahead of the rear axle
    effect: Vicon reference point
    value: 0.115
    unit: m
    param: null
    measured: marker_ahead
    note: "measured from the poses, not by the diagnosis: the rear axle's no-slip kinematics over the three logs pooled (gcs.ident.marker_geometry)"
  - name: Vicon point forward of the CoG
    effect: Vicon reference point
    value: 0.0220
    unit: m
    param: marker_offset.forward_m
    note: "0.115 m ahead of the rear axle less the CoG's 0.1735 * 0.847 / 1.580 = 0.0930 m (axle loads)"
  - name: Vicon point lateral
    effect: Vicon reference point
    value: -0.01
    unit: m
    param: marker_offset.left_m
  - name: Vicon yaw offset
    effect: Vicon reference point
    value: 0.0077
    unit: rad
    param: null
    measured: marker_yaw_offset
    note: "no catalogue parameter (a constant heading offset of the pose); measured from the poses with the point ahead of the rear axle"
  - name: IMU and encoder lag behind Vicon
    value: 0.09
    unit: s
    param: null
    measured: stream_lag
    note: "measured from the on-board streams, not by the diagnosis (which reads only the Vicon pose and the commands): each log's IMU yaw rate and encoder speed rows against the pose's (gcs.ident.stream_lag, printed by rover-gcs import dart); ours per log and stream"
model:                          # the authors' whole car_1 model (their dart_dynamic_models.py at HEAD), for
                                # gcs/diagnose/dart_reference.py; their symbols in the comments
  mass_kg: 1.580                # m
  mass_front_kg: 0.847          # m_front_wheel
  mass_rear_kg: 0.733           # m_rear_wheel
  wheelbase_m: 0.1735           # l
  width_m: 0.08                 # l_width (for their Jz = m (l^2 + l_width^2) / 12)
  marker_ahead_of_rear_axle_m: 0.115   # lr_reference
  marker_left_m: -0.01          # l_lateral_shift_reference
  yaw_offset_rad: 0.00768628716468811  # theta_correction
  motor_gain_n: 25.35849952697754      # a_m
  motor_falloff_n_s_per_m: 4.815326690673828   # b_m
  throttle_deadband: 0.16377617418766022       # -c_m
  throttle_lag_s: 0.0843319296836853           # time_C_m
  coulomb_n: 1.2659882307052612                # a_f
  coulomb_sharpness_s_per_m: 7.666370391845703 # b_f
  linear_n_s_per_m: 0.7393041849136353         # c_f
  quadratic_n_s2_per_m2: -0.11231517791748047  # d_f
  steer_slope_left: 1.392930030822754          # a_s
  steer_limit_left_rad: 0.36576229333877563    # b_s
  steer_offset: -0.027004032135009766          # c_s (their 0.0029959678649902344 - 0.03)
  steer_limit_right_rad: 0.5147881507873535    # d_s
  steer_slope_right: 1.0230425596237183        # e_s
  steer_lag_s: 0.12851488590240479             # k_stdn (a continuous-time constant in their integrator)
  front_peak: 0.8406859636306763               # -d_t_f
  front_shape: 0.8407371044158936              # c_t_f
  front_stiffness_per_rad: 8.598039627075195   # b_t_f
  rear_peak: 0.8546739816665649                # -d_t_r
  rear_shape: 0.959108829498291                # c_t_r
  rear_stiffness_per_rad: 11.54928207397461    # b_t_r
  steering_drag_offset: -0.11826395988464355   # a_stfr
  steering_drag_per_rad: 5.915864944458008     # b_stfr
  steering_drag_speed_n_s_per_m: 0.22619032859802246  # d_stfr
  steering_drag_n: 0.7793111801147461          # e_stfr
