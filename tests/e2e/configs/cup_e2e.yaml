# Issue 8: two UAVs fly to goals 2.5 m behind a concave cup of 34 spheres (bench_random's cup generator,
# `_cup_spheres(np.random.default_rng(1), apex_n=7.0, lateral=(0, 0))`, rounded to mm): a cap of curvature
# radius ~3 m opening south towards the starts, deepest point 7 m north, neighbouring spheres at most 0.12 m
# apart; the widest hole between them lets a UAV centre through at ~0.43 m from the nearest surface, inside
# the layer's obstacle margin (0.5 m + the node's 0.5 m tracking margin). Each node builds the geodesic
# attraction of its own goals (navigation.GoalNavigation) before it arms and flies around the rim. Without it
# (add `navigation: {enabled: false}`) the straight-line attraction leads into the cup: one UAV alone stays
# trapped there; these two circled inside it for ~25 s before their pair veers carried them out over the rim
# (docs/science.md, "What is not done"). Default method (safe) stated explicitly. Local NED, z down.
name: cup_e2e
params:
  method: safe
run: {duration_s: 40.0, arrival_tolerance_m: 0.3}
schedule:
- {formation: goal}
vehicles:
- sysid: 1
  start_ned_m: [0.0, -1.0, -10.0]
- sysid: 2
  start_ned_m: [0.0, 1.0, -10.0]
formations:
  goal:
    shape: explicit
    slots_ned_m:
    - [9.5, -1.0, -10.0]
    - [9.5, 1.0, -10.0]
obstacles:
- {kind: sphere, center_ned_m: [7.000, 0.000, -10.000], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, -0.482, -8.822], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, -1.221, -9.643], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, -1.041, -10.732], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, -0.077, -11.270], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, 0.945, -10.852], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, 1.256, -9.792], radius_m: 0.593}
- {kind: sphere, center_ned_m: [6.718, 0.620, -8.889], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, -2.044, -8.931], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, -2.305, -10.097], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, -1.948, -11.236], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, -1.069, -12.044], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, 0.097, -12.305], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, 1.236, -11.948], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, 2.044, -11.069], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, 2.305, -9.903], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, 1.948, -8.764], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, 1.069, -7.956], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, -0.097, -7.695], radius_m: 0.593}
- {kind: sphere, center_ned_m: [5.924, -1.236, -8.052], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 1.365, -12.569], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 2.344, -11.723], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 2.859, -10.535], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 2.808, -9.241], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 2.201, -8.098], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 1.158, -7.331], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -0.115, -7.093], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -1.365, -7.431], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -2.344, -8.277], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -2.859, -9.465], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -2.808, -10.759], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -2.201, -11.902], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, -1.158, -12.669], radius_m: 0.593}
- {kind: sphere, center_ned_m: [4.768, 0.115, -12.907], radius_m: 0.593}
threats: []
geofence:
  min_ned_m: [-20, -20, -30]
  max_ned_m: [30, 20, 0]
