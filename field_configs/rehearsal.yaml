# Revisit rehearsal: the embedded default. The in-process closed loop (revisit rehearse)
# and the tests use it. Every key is documented in mission/config.py and planning/config.py.
name: rehearsal
camera:            # 1280 x 960, 70 deg HFOV -> f = 914 px; at 120 m about 13 cm per pixel
  width: 1280
  height: 960
  hfov_deg: 70.0
rig:
  kind: five       # five fixed cameras: one stop captures all five orientations
  tilt_deg: 30.0
planning:
  safe_height_m: 120.0
  sample_spacing_m: 3.0
  removal_spacing_m: null  # e.g. 6: the removal on samples 6 m apart, checked on all (1.7-2.8x faster at 0.8 km², planning.coverage)
  prior_radius_m: 15.0
  min_observers: 20   # samples fewer candidate stations see are not a hard coverage constraint (docs/planning.md)
  realtime_radius_m: 5.0
  max_range_m: 300.0
  max_incidence_deg: 75.0
  omega: 3.0
  gamma: 2.0
  top_k: 10
  phi: 0.3
perception:
  matcher: sift
  recent_views: 8
vehicle:
  connection_url: udpin://0.0.0.0:14540
  cruise_speed_m_s: 10.0
  max_accel_m_s2: 3.0
  yaw_rate_deg_s: 60.0
  capture_time_s: 1.0
  max_altitude_m: 150.0
  geofence_margin_m: 40.0
  battery_reserve_pct: 25.0
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
simulation:
  realism_profile: default
  gnss_sigma_m: 1.0
  attitude_sigma_deg: 0.5
