# The real ArduPilot Rover 4.x firmware (SITL build) with the project's RC model as its physics:
# `rover-sitl --firmware ../shared/ardupilot/ardurover -I N` (TCP 5760+10N). Set up as an
# indoor mocap lab without GPS (docs/REAL_ROVER.md): the firmware boots with
# config/firmware/indoor_mocap.parm; the GCS checks and sets the run-time parameters below and
# sends the mocap poses as VISION_POSITION_ESTIMATE so the vehicle's EKF runs on them.
profile:
  name: ardupilot_sitl
  description: ArduPilot Rover 4.x SITL firmware (rover-sitl --firmware), indoor mocap settings
  connection: "tcp:127.0.0.1:5760"
  zenoh_connect: ["tcp/127.0.0.1:7447"]
  firmware: rover4
  sysid_mygcs: 255
  rover_name: rover1
  gcs:
    override_hz: 10.0
    servo_rate_hz: 20.0
    vision: vision_position_estimate
    vision_rate_hz: 30.0
    arm_wait_s: 30.0           # pre-arm: accelerometers agree 10 s after boot, vision healthy
    vehicle_params:            # run-time settings (the boot-time ones are in the parm overlay)
      ARMING_CHECK: 1          # every check: MANUAL needs no position, vision must be healthy
      EK3_SRC1_POSXY: 6        # ExternalNav
      EK3_SRC1_VELXY: 0
      EK3_SRC1_POSZ: 1         # barometer
      EK3_SRC1_YAW: 6          # ExternalNav
      FS_ACTION: 2             # Hold
      FS_TIMEOUT: 1.5
      FS_THR_ENABLE: 1
      RC_OVERRIDE_TIME: 3.0
    safety:
      mocap_timeout_s: 1.0
      max_pos_std_m: 0.5
      geofence: [-3.0, 40.0, -4.0, 4.0]
      heartbeat_timeout_s: 3.0
  notes:
    - "start: rover-sitl --firmware ../shared/ardupilot/ardurover -I 0; mocap-bridge --source sitl"
    - "boot-time (reboot needed): GPS1_TYPE 0, VISO_TYPE 1, COMPASS_USE 0 (config/firmware/indoor_mocap.parm)"
