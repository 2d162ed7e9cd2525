# A CARMEN log replayed as it is: the robot's only sensor is its planar laser (dense), odometry comes
# from each FLASER line's own robot pose (io/carmen.py read_carmen odometry="laser", as gmapping reads
# CARMEN logs; ODOM lines are counted, not used). No CAN encoders. SLAM profile: configs/slam_lidar.yaml.
# Intel (Seattle), fr079 and MIT CSAIL were recorded with Pioneer-class robots and SICK LMS lasers.
name: carmen_lidar
description: CARMEN log robot (Intel / fr079 / MIT CSAIL), SICK LMS front laser, odometry from the log
# SLAM profile used by `run` / `compare` when no --config is given (dense planar laser; docs/carmen.md).
slam_config: slam_lidar.yaml
drive:
  # Not used when replaying a log (odometry is given as poses, not wheel rates). The Drive model
  # requires it; wheel numbers are nominal Pioneer 2-DX class values (not measured).
  wheel_radius: 0.0825       # m, nominal (16.5 cm Pioneer wheels)
  wheel_base: 0.33           # m, nominal
  gear_ratio: 19.7           # nominal
  motor_max_rpm: 6000        # nominal
  max_speed: 0.5             # m/s, fr079 PARAM robot_max_t_vel 0.50
  max_yaw_rate: 0.78         # rad/s, fr079 PARAM robot_max_r_vel 0.78
  max_acceleration: 0.5      # m/s^2, fr079 PARAM robot_acceleration 0.50
  # 0.47 m x 0.41 m: fr079 PARAM robot_length 0.47, robot_width 0.41, centred on base_link
  footprint: [[-0.235, -0.205], [0.235, -0.205], [0.235, 0.205], [-0.235, 0.205]]
lasers:
  - name: laser
    # Intel PARAM robot_frontlaser_offset 0.0 (fr079: -0.04); the FLASER laser pose equals the robot
    # pose in the Intel log. Height: not in the logs; 0.3 m is a nominal SICK-on-Pioneer height.
    mount: {x: 0.0, y: 0.0, z: 0.3, yaw: 0.0}
    # SICK LMS: 80 m maximum range (fr079 PARAM robot_front_laser_max 80.99); the logs write 81.83 /
    # 81.91 m for "no return". Below 0.01 m there is no valid reading.
    range_window: [0.01, 80.0]
    fov: 3.141592653589793   # rad: FLASER scans span 180 deg (1 deg for 180 beams, 0.5 deg for 360/361)
    publish: true
