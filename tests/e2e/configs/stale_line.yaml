# Five UAVs abreast, 5 m apart, fly 24 m north (the stale-neighbour e2e test: one vehicle is cut off).
name: stale_line
run: {duration_s: 90, arrival_tolerance_m: 0.5}
vehicles:
  - {sysid: 1, start_ned_m: [0, -10, -5]}
  - {sysid: 2, start_ned_m: [0, -5, -5]}
  - {sysid: 3, start_ned_m: [0, 0, -5]}
  - {sysid: 4, start_ned_m: [0, 5, -5]}
  - {sysid: 5, start_ned_m: [0, 10, -5]}
formations:
  target: {shape: line, center_ned_m: [24, 0, -5], spacing_m: 5, axis: east}
schedule:
  - formation: target
geofence: {min_ned_m: [-10, -25, -20], max_ned_m: [40, 25, 0]}
guidance: {start_timeout_s: 5}
