# Parameters of register_node (ropnet_ros/params.py holds the schema, ranges and descriptions).
# ros2 run ropnet_ros register_node --ros-args -r points:=/velodyne_points \
#   --params-file $(ros2 pkg prefix ropnet_ros)/share/ropnet_ros/config/register_node.yaml
register_node:
  ros__parameters:
    checkpoint: ''            # empty: the packaged default checkpoint
    checkpoint_retry_s: 5.0   # a checkpoint that fails to load is tried again; 0: stop at start
    device: cpu               # cpu, cuda or cuda:N
    odom_frame: odom
    base_frame: ''            # empty: the cloud's frame_id
    publish_tf: true
    frames:
      sensor_to_base: ''      # x y z roll pitch yaw (m, rad) or x y z qx qy qz qw; tf2 wins
      invert_tf: false        # broadcast base_frame -> odom_frame (odom already has a parent)
    publish_overlap_cloud: true
    qos:
      reliability: best_effort  # best_effort (sensor data) or reliable
      depth: 5
    registration:
      voxel_size_m: 0.0       # 0: automatic, from the cloud's extent
      max_dense_points: 6000  # bounds the time per frame
      min_range_m: 0.0
      max_range_m: 0.0        # 0: no limit
      num_points: 717
      refine: true
      refine_objective: symmetric  # or plane
      refine_starts: 8        # extra ICP starts 25 deg around the network estimate; 0: off
      refine_turn_candidates: 2  # far starts (30/60 deg about the target's axes); 0: off
      network_turns: 6        # network on turned copies of the source (poor fit only); 0: off
      refine_fitness_tolerance: 0.01  # ICP kept at up to 1 % less fitness when its RMSE is lower
      refine_features: true   # FPFH + FGR candidate where the frame still fits poorly
      compile: false          # torch.compile the network at start (needs a C++ compiler)
      min_fitness: 0.3
      min_condition_ratio: 0.02  # invalid when the geometry leaves a motion unconstrained
      min_quality: 0.0        # calibrated quality gate (docs/quality.md); 0: off
    tracking:
      max_invalid_in_row: 5
      reset_restarts_pose: false
      motion_prior: none  # or constant_velocity: the last motion is a second ICP start
      predict_on_invalid: true   # an invalid frame publishes the constant-velocity prediction
      prediction_decay: 0.5      # its velocity factor per further invalid frame in a row
      remap_degenerate: false    # degenerate frames keep the directions they constrain
      target: previous           # or local_map: scan-to-map ICP, the network where it fails
    local_map:                   # tracking.target: local_map
      voxel_size_m: 1.0
      max_points_per_voxel: 20   # map points <= 20 x occupied voxels
      radius_m: 100.0            # map points farther from the sensor are dropped
      max_correspondence_m: 2.0  # first gate of the map ICP
      min_fitness: 0.5           # below: the network registers the frame
      backend: auto              # small_gicp where installed (pip extra lidar), else numpy
      num_threads: 1             # small_gicp's OpenMP threads
    deskew:
      enabled: true           # clouds with per-point times are corrected to their stamp
      time_field: ''          # empty: t (ns), time (s), timestamp (s, absolute), offset_time (ns)
      time_unit: auto         # auto, s, ms, us or ns
      time_base: auto         # auto, relative (to the stamp) or absolute (since the epoch)
    path:
      max_length: 1000        # poses in ~/path; 0: not published
    covariance:
      position_m2: 1.0e-4
      rotation_rad2: 1.0e-4
      linear_velocity_m2_s2: 1.0e-2
      angular_velocity_rad2_s2: 1.0e-2
      scale_by_quality: true
    diagnostics:
      period_s: 1.0
