# mocap-bridge reading a real OptiTrack Motive over NatNet (unicast by default).
# Rigid body ids are the "Streaming ID"s of the rigid bodies in Motive.
# Axes: Motive streams a right-handed Y-up world (x, y up, z). With the usual ground-plane
# calibration our ENU frame is x_enu = x_motive, y_enu = -z_motive, z_enu = y_motive; yaw is the
# heading of the rigid body's `body_forward` axis (the body axis that pointed along the rover's
# nose when the rigid body was created) projected on the ground, plus `yaw_offset_rad`.
# If Motive is set to Z-up streaming, use x: x, y: y, z: z.
bridge:
  source: natnet
  rovers:
    - {name: rover1, rigid_body_id: 1}
    - {name: rover2, rigid_body_id: 2}
  disturbance: clean          # a real mocap: add nothing (or emulate a worse one)
  metadata: full              # NatNet frame numbers and Motive timestamps passed through
  natnet:
    server: 192.168.1.10:1510 # Motive's command address
    local_ip: 192.168.1.20    # this machine's address on the mocap network
    multicast: false
    axes: {x: x, y: -z, z: y, body_forward: x, yaw_offset_rad: 0.0}
