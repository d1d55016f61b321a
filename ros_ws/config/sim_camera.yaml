# The sim overhead camera (topofold_sim.camera.CameraConfig defaults), ROS camera_calibration
# format plus table_pose (p_cam = R_cam_table p_table + t_cam_table); for the camera bridge.
image_width: 256
image_height: 256
camera_name: sim_overhead
camera_matrix:
  rows: 3
  cols: 3
  data:
  - 309.01933598375615
  - 0.0
  - 128.0
  - 0.0
  - 309.01933598375615
  - 128.0
  - 0.0
  - 0.0
  - 1.0
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data:
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
rectification_matrix:
  rows: 3
  cols: 3
  data:
  - 1.0
  - 0.0
  - 0.0
  - 0.0
  - 1.0
  - 0.0
  - 0.0
  - 0.0
  - 1.0
projection_matrix:
  rows: 3
  cols: 4
  data:
  - 309.01933598375615
  - 0.0
  - 128.0
  - 0.0
  - 0.0
  - 309.01933598375615
  - 128.0
  - 0.0
  - 0.0
  - 0.0
  - 1.0
  - 0.0
table_pose:
  R_cam_table:
  - 1.0
  - 0.0
  - 0.0
  - 0.0
  - -1.0
  - 0.0
  - 0.0
  - 0.0
  - -1.0
  t_cam_table:
  - 0.0
  - 0.0
  - 1.1
