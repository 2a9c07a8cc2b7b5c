# Three UAVs in a row fly 12 m north (short e2e runs: takeover, restart).
name: three_short
run: {duration_s: 40, arrival_tolerance_m: 0.3}
vehicles:
  - {sysid: 1, start_ned_m: [0, -4, -5]}
  - {sysid: 2, start_ned_m: [0, 0, -5]}
  - {sysid: 3, start_ned_m: [0, 4, -5]}
formations:
  target: {shape: line, center_ned_m: [12, 0, -5], spacing_m: 4, axis: east}
schedule:
  - formation: target
geofence: {min_ned_m: [-10, -20, -20], max_ned_m: [30, 20, 0]}
guidance: {start_timeout_s: 5}
