# Issue 8: a threat at 1.5 x the node's v_max on stock ArduCopter (1.05 m/s) aimed at the centre of a
# hovering 3x3 formation. Default method (safe). Local NED, z down.
# The threat starts 42 m from the formation and reaches it about 27 s after the emulator starts: after the
# take-off even on a loaded machine. (From 22 m it arrived at 14-16 s; when the nodes started late on a
# loaded machine a UAV was still in its take-off climb, which ArduCopter flies by itself and during which
# the node sends no setpoint, so nothing could dodge: both hits in two runs of 2026-12-21 (not real time)
# were at the end of the climb.) The test holds 25 s, so its run cannot end before the threat has passed.
name: threat_cross
run: {duration_s: 70.0, arrival_tolerance_m: 0.3}
schedule:
- {formation: goal}
vehicles:
- sysid: 1
  start_ned_m: [-3.0, -3.0, -10.0]
- sysid: 2
  start_ned_m: [-3.0, 0.0, -10.0]
- sysid: 3
  start_ned_m: [-3.0, 3.0, -10.0]
- sysid: 4
  start_ned_m: [0.0, -3.0, -10.0]
- sysid: 5
  start_ned_m: [0.0, 0.0, -10.0]
- sysid: 6
  start_ned_m: [0.0, 3.0, -10.0]
- sysid: 7
  start_ned_m: [3.0, -3.0, -10.0]
- sysid: 8
  start_ned_m: [3.0, 0.0, -10.0]
- sysid: 9
  start_ned_m: [3.0, 3.0, -10.0]
formations:
  goal:
    shape: explicit
    slots_ned_m:
    - [-3.0, -3.0, -10.0]
    - [-3.0, 0.0, -10.0]
    - [-3.0, 3.0, -10.0]
    - [0.0, -3.0, -10.0]
    - [0.0, 0.0, -10.0]
    - [0.0, 3.0, -10.0]
    - [3.0, -3.0, -10.0]
    - [3.0, 0.0, -10.0]
    - [3.0, 3.0, -10.0]
obstacles: []
threats:
- name: red
  start_ned_m: [0.0, 45.0, -10.0]
  velocity_ned_mps: [0.0, -1.5750000000000002, 0.0]
  radius_m: 0.5
geofence:
  min_ned_m: [-40, -40, -30]
  max_ned_m: [40, 40, 0]
