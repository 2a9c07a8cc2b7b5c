# One UAV flies 14 m north (the telemetry-outage e2e run).
name: one_short
run: {duration_s: 40, arrival_tolerance_m: 0.3}
vehicles:
  - {sysid: 1, start_ned_m: [0, 0, -5]}
formations:
  target: {shape: explicit, slots_ned_m: [[14, 0, -5]]}
schedule:
  - formation: target
geofence: {min_ned_m: [-10, -20, -20], max_ned_m: [30, 20, 0]}
guidance: {start_timeout_s: 0}
