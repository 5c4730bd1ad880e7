# rover-gcs run defaults (LiveConfig, gcs/live/loop.py). Times in the vehicle's clock (s).
gcs:
  path: "sine:amplitude=1,wavelength=8,length=32"
  filter: ekf_b_adp
  controller: stanley
  vehicle_profile: dcsc_rover
  v_ref_mps: 0.4
  control_rate_hz: 10.0
  override_hz: 10.0
  heartbeat_hz: 1.0
  servo_rate_hz: 20.0
  duration_s: 0.0             # 0: until the path's end
  max_duration_s: 600.0
  init_frames: 5
  first_frame_timeout_wall_s: 15.0
  p0_diag: [1.0e-4, 1.0e-4, 1.0e-4]
  safety:
    mocap_timeout_s: 1.0
    max_pos_std_m: 0.5
    geofence: null
    heartbeat_timeout_s: 3.0
    expected_speedup: 1.0
    auto_resume: true
    resume_after_s: 0.3
