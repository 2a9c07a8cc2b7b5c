# Three UAVs fly 8 m north in a line; a ground station then commands formation "column" with
# tools/set_formation.py (the live formation-command e2e run). The schedule never reaches "column" alone.
name: three_formations
run: {duration_s: 60, arrival_tolerance_m: 0.3}
vehicles:
  - {sysid: 1, start_ned_m: [0, -4, -5]}
  - {sysid: 2, start_ned_m: [0, 0, -5]}
  - {sysid: 3, start_ned_m: [0, 4, -5]}
formations:
  line: {shape: line, center_ned_m: [8, 0, -5], spacing_m: 4, axis: east}
  column: {shape: line, center_ned_m: [12, 0, -5], spacing_m: 4, axis: north}
schedule:
  - formation: line
geofence: {min_ned_m: [-10, -20, -20], max_ned_m: [30, 20, 0]}
guidance: {start_timeout_s: 5}
