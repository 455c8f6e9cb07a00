# Revisit against a real PX4 SITL on this machine (PX4 v1.16, `make px4_sitl sihsim_quadx`).
# PX4 SITL sends MAVLink to UDP 14540 for an offboard API: listen there.
# For the demo scene put the SITL at the scene origin and slow its battery drain, once in
# the PX4 shell (saved; restart PX4): param set SIH_LOC_LAT0 60.1699; param set SIH_LOC_LON0
# 24.9384; param set SIH_LOC_H0 12; param set SIM_BAT_DRAIN 1200 (docs/vehicle.md).
name: px4-sitl
camera:
  width: 1280
  height: 960
  hfov_deg: 70.0
rig:
  kind: five
  tilt_deg: 30.0
planning:
  safe_height_m: 120.0
vehicle:
  connection_url: udpin://0.0.0.0:14540
  cruise_speed_m_s: 10.0
  takeoff_altitude_m: 20.0
  max_altitude_m: 150.0
  geofence_margin_m: 40.0
  battery_reserve_pct: 25.0
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
simulation:
  realism_profile: default
