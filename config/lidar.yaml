# Preset for an outdoor spinning LiDAR (Ouster, Velodyne, Hesai, ...), set on top of
# register_node.yaml: `ros2 launch ropnet_ros register.launch.py preset:=lidar`, or
# `ropnet-replay BAG --params config/lidar.yaml`. Only the parameters it changes are here.
#
# Chosen on the simulated rolling-shutter street at 10 Hz and 5 Hz (benchmarks/bench_lidar.py,
# one parameter at a time; the tables are in docs/benchmarks.md):
#   voxel_size_m 1.25: the smallest voxel whose p95 per frame stayed within the 10 Hz period
#     (100 ms) on a loaded 2-core AVX2 CPU; ATE 0.035 m (10 Hz) / 0.086 m (5 Hz), against
#     0.031 / 0.076 m at 1.0 m (p95 132 ms) and 0.040 / 0.102 m at 1.5 m.
#   radius_m 100: 40, 60 and 100 m agree within 2 % on the simulated 40 m LiDAR; 100 m keeps
#     the far returns of longer-range sensors.
#   min_fitness 0.5: 0.3, 0.5 and 0.7 gave the same trajectory (the gate never triggered).
#   deskew on: ATE 0.031 against 0.053 m without (10 Hz), 0.076 against 0.201 m (5 Hz).
#   min_range_m 1.0 (the robot's own body) and the constant-velocity prior for the network's
#     frames: no change on the street (nothing within 1 m; the network ran on 1 frame of 199).
# The local map runs on small_gicp where it is installed (the `lidar` extra), else on numpy:
#   ATE 0.0069 / 0.040 m (10 / 5 Hz) and about a third of the time per sweep against
#   0.035 / 0.086 m on numpy.
register_node:
  ros__parameters:
    registration:
      min_range_m: 1.0
    tracking:
      motion_prior: constant_velocity
      target: local_map
    local_map:
      voxel_size_m: 1.25
      radius_m: 100.0
      min_fitness: 0.5
    deskew:
      enabled: true
