# The project's SITL (`rover-sitl`): ArduPilot Rover 4.x behaviour (RC_OVERRIDE_TIME 3 s,
# 500 ms radio failsafe + FS_TIMEOUT 1.5 s -> HOLD), MAVLink over UDP to the GCS or TCP 5760.
profile:
  name: sitl
  description: rover-sitl on loopback (rover-gcs demo starts it on free ports)
  connection: "udpin:127.0.0.1:14550"      # rover-sitl --udp-out 127.0.0.1:14550
  zenoh_connect: ["tcp/127.0.0.1:7447"]    # rover-sitl --zenoh-listen tcp/127.0.0.1:7447
  firmware: sitl
  sysid_mygcs: 255
  rover_name: rover1
  gcs:
    override_hz: 10.0
    servo_rate_hz: 20.0
    safety:
      mocap_timeout_s: 1.0
      max_pos_std_m: 0.5
      geofence: [-3.0, 40.0, -4.0, 4.0]
      heartbeat_timeout_s: 3.0
      mocap_clock: vehicle     # mocap stamps are SITL sim time = the vehicle's boot clock
      wall_backstop_s: 0.5
