# The DCSC lab rover: Erle-Brain 3 running APMrover2 (ArduPilot Rover 3.x era), WiFi to the GCS,
# OptiTrack Motive mocap through `mocap-bridge --source natnet`. See docs/REAL_ROVER.md.
#
# Rover 3.x differences the GCS relies on (ardupilot_rover.md 3.5):
# - no RC_OVERRIDE_TIME: an override stays until released with 0 (the GCS releases on exit);
# - throttle failsafe after 2 s without RC frames (overrides count), then FS_TIMEOUT (5 s
#   default) -> FS_ACTION (2 = Hold): a crashed GCS leaves the rover coasting up to ~7 s, so
#   set FS_TIMEOUT to 1-2 s on the board and keep the geofence tight;
# - only channels 1-8 are read; SET_MODE fallback for mode changes.
profile:
  name: erlebrain
  description: Erle-Brain 3 (APMrover2 3.x) over WiFi, OptiTrack mocap
  connection: "udpin:0.0.0.0:14550"         # the board's telemetry: -A udp:<GCS IP>:14550
  zenoh_connect: ["tcp/127.0.0.1:7447"]     # mocap-bridge on the GCS machine listens here
  firmware: rover3
  sysid_mygcs: 255
  rover_name: rover1
  mocap_axes: {x: "x", y: "-z", z: "y"}     # Motive Y-up -> ENU (mocap_bridge/frames.py)
  gcs:
    override_hz: 20.0          # WiFi loses packets: resend faster than the 2 s failsafe needs
    servo_rate_hz: 10.0
    heartbeat_hz: 1.0
    max_hold_s: 5.0            # a hold longer than this ends the run
    safety:
      mocap_timeout_s: 0.5     # lab rule: stop quickly when the markers are lost
      max_pos_std_m: 0.3
      geofence: [-2.0, 2.0, -2.0, 2.0]   # measure your tracked volume; metres, ENU, mocap origin
      heartbeat_timeout_s: 3.0
      expected_speedup: 1.0
      auto_resume: false       # a real rover stays in HOLD after a safety stop until the run ends
  notes:
    - "check: rover-gcs check --master udpin:0.0.0.0:14550 --zenoh-connect tcp/127.0.0.1:7447 --name rover1"
    - "SYSID_MYGCS must be 255 (or start the GCS with --source-system equal to it)"
    - "FS_THR_ENABLE 1, FS_ACTION 2 (Hold), FS_TIMEOUT 1.5"
