# A real quadcopter: a PX4 multicopter with a single 3-axis gimbal camera, telemetry over
# a serial radio, Zenoh over the video/data link to the companion computer's router.
# Copy this file, then fill in YOUR camera's calibration and YOUR airframe's figures.
name: field-example
camera:                 # from a calibration (OpenCV model), not from the datasheet
  width: 1280
  height: 960
  fx: 914.0
  fy: 914.0
  cx: 639.5
  cy: 479.5
  k1: -0.012
  k2: 0.004
rig:
  kind: gimbal          # one camera: each orientation is its own stop (gimbal pitch + yaw)
  tilt_deg: 30.0
planning:
  safe_height_m: 120.0  # check local regulation (EU open category: 120 m AGL)
  sample_spacing_m: 3.0
  removal_spacing_m: null  # e.g. 6: the removal on samples 6 m apart, checked on all (1.7-2.8x faster at 0.8 km², planning.coverage)
perception:
  texture_budget_mb: 2048   # T1 textures kept in memory (MB); a bigger T1 loses its finest texels first
vehicle:
  connection_url: serial:///dev/ttyUSB0:57600
  cruise_speed_m_s: 8.0
  climb_speed_m_s: 2.5
  capture_time_s: 2.0
  takeoff_altitude_m: 30.0
  max_altitude_m: 130.0
  min_clearance_m: 25.0
  geofence_margin_m: 30.0
  battery_capacity_wh: 120.0
  power_w: 420.0
  battery_reserve_pct: 30.0
bus:
  mode: client
  connect: ["tcp/192.168.144.10:7447"]   # the companion computer's zenoh router
  multicast_scouting: false
  capture_timeout_s: 8.0
  capture_retries: 2
console:
  host: 127.0.0.1
  port: 8765
camera_node:              # revisit camera on the companion computer
  # the flight controller's MAVLink as mavlink-router hands it to local clients: the
  # node reads the pose at exposure itself (FrameMeta.pose_source = mavlink)
  mavlink: udpin://127.0.0.1:14601
  pose_max_age_s: 0.5
