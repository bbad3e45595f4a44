# Preset for a depth camera on objects and rooms at short range, set on top of
# register_node.yaml: `ros2 launch ropnet_ros register.launch.py preset:=depth_camera`, or
# `ropnet-replay BAG --params config/depth_camera.yaml`. Only the parameters it changes are here.
#
# Chosen on the simulated turntable (a 160x120 depth camera orbiting objects at 0.9 m, 3 deg a
# frame; benchmarks/bench_lidar.py --scene turntable --frames 20, docs/benchmarks.md): the local
# map at a 2 cm voxel gave ATE 1.4 mm and 46 ms a frame, against 3.5 mm and 6.2 s for the
# defaults (the network on every frame) on the same loaded 2-core CPU; 1 cm: 1.2 mm at 142 ms,
# 4 cm: 3.5 mm. The first gate is two voxels (as the lidar preset's 2 m at 1 m), the radius the
# simulated camera's 3 m reach (not swept). Depth cameras have no per-point times: deskewing off.
# No range limit: the simulation has nothing beyond the camera's reach to choose one on.
register_node:
  ros__parameters:
    tracking:
      target: local_map
    local_map:
      voxel_size_m: 0.02
      max_correspondence_m: 0.04
      radius_m: 3.0
    deskew:
      enabled: false
