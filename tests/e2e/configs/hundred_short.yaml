# One hundred UAVs (10 x 10, 3 m) climb to 4 m and move 6 m north: the single-process scale run.
name: hundred_short
run: {duration_s: 40, arrival_tolerance_m: 0.3}
vehicles: {count: 100, first_sysid: 1, center_ned_m: [0, 0, -4], spacing_m: 3, columns: 10}
formations:
  target: {shape: grid, center_ned_m: [6, 0, -4], spacing_m: 3, columns: 10}
schedule:
  - formation: target
geofence: {min_ned_m: [-30, -30, -20], max_ned_m: [40, 30, 0]}
guidance: {start_timeout_s: 3, log_every: 5}
