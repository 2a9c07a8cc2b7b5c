# Six UAVs for the vehicle-network runs (tests/e2e/test_vehicle_network.py, issue 11): a 2 x 3 block flies 10 m
# north, then closes into one east-west line between its two rows (the rows interleave: 1 4 2 5 3 6), with
# neighbours heard only through the routers and the mesh. Local NED, z down. (A full 180-degree turn of the block,
# 2 and 5 head-on, came within 0.49 m even with the emulator's loss-free relay: too dense for the 2 m rho0.)
name: net_six
run: {duration_s: 60, arrival_tolerance_m: 0.3}
vehicles:
  - {sysid: 1, start_ned_m: [0, -4, -5]}
  - {sysid: 2, start_ned_m: [0, 0, -5]}
  - {sysid: 3, start_ned_m: [0, 4, -5]}
  - {sysid: 4, start_ned_m: [4, -4, -5]}
  - {sysid: 5, start_ned_m: [4, 0, -5]}
  - {sysid: 6, start_ned_m: [4, 4, -5]}
formations:
  block: {shape: explicit, slots_ned_m: [[10, -4, -5], [10, 0, -5], [10, 4, -5], [14, -4, -5], [14, 0, -5], [14, 4, -5]]}
  line: {shape: explicit, slots_ned_m: [[12, -10, -5], [12, -2, -5], [12, 6, -5], [12, -6, -5], [12, 2, -5], [12, 10, -5]]}
schedule:
  - formation: block
  - formation: line
    after_arrival: true
    hold_s: 1
geofence: {min_ned_m: [-10, -20, -20], max_ned_m: [30, 20, 0]}
guidance: {start_timeout_s: 5}
