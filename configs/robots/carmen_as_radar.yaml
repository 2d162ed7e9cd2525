# A CARMEN log degraded to what three TI IWR1843AOP radars would see (io/carmen_radar.py, settings in
# configs/carmen_radar.yaml): FRONT / LEFT / RIGHT sectors of +-60 deg at the laser's pose, the chirp
# file's 0.05-3.0 m CFAR window, sparse detections, chirp-derived range/azimuth noise. Yields RadarFrame
# events (no LaserScan) plus the log's odometry poses. With a 180 deg laser the left and right radars
# only see the front half of their sector (docs/carmen.md).
name: carmen_as_radar
description: CARMEN log laser degraded to 3 x IWR1843AOP (front, left, right) at the laser pose
# SLAM profile used by `run` / `compare` when no --config is given (the log's odometry and robot; docs/carmen.md).
slam_config: slam_carmen_radar.yaml
drive:
  # Not used when replaying a log; see carmen_lidar.yaml for the sources of these numbers.
  wheel_radius: 0.0825       # m, nominal Pioneer 2-DX class
  wheel_base: 0.33           # m, nominal
  gear_ratio: 19.7           # nominal
  motor_max_rpm: 6000        # nominal
  max_speed: 0.5             # m/s, fr079 PARAM robot_max_t_vel
  max_yaw_rate: 0.78         # rad/s, fr079 PARAM robot_max_r_vel
  max_acceleration: 0.5      # m/s^2, fr079 PARAM robot_acceleration
  footprint: [[-0.235, -0.205], [0.235, -0.205], [0.235, 0.205], [-0.235, 0.205]]   # fr079 robot_length/width
lasers:
  - name: laser
    mount: {x: 0.0, y: 0.0, z: 0.3, yaw: 0.0}   # as carmen_lidar.yaml
    range_window: [0.01, 80.0]                  # SICK LMS, as carmen_lidar.yaml
    fov: 3.141592653589793
    publish: false            # the scans only feed the radars
radar_base: {x: 0.0, y: 0.0, z: 0.0}
radars:                       # all three at the laser's pose (same x, y, z), looking front / left / right
  - name: front
    chirp: chirps/iwr1843aop_thesis.cfg
    swap_azimuth_elevation: true                # as mounted on the thesis robot
    mount: {x: 0.0, y: 0.0, z: 0.3, yaw: 0.0}
    range_window: [0.05, 3.0]                   # chirp file cfarFovCfg range window 0.05-3.0 m
    height_band: [0.0, 0.8]                     # thesis pointcloud_to_laserscan min/max_height
  - name: left
    chirp: chirps/iwr1843aop_thesis.cfg
    swap_azimuth_elevation: true
    mount: {x: 0.0, y: 0.0, z: 0.3, yaw: 1.5707963267948966}
    range_window: [0.05, 3.0]
    height_band: [0.0, 0.8]
  - name: right
    chirp: chirps/iwr1843aop_thesis.cfg
    swap_azimuth_elevation: true
    mount: {x: 0.0, y: 0.0, z: 0.3, yaw: -1.5707963267948966}
    range_window: [0.05, 3.0]
    height_band: [0.0, 0.8]
