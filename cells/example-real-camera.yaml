# A 640x480 UVC camera as ROS camera_calibration writes its camera_info (replace with your
# own: `ros2 run camera_calibration cameracalibrator`, or `cell calibrate camera`).
image_width: 640
image_height: 480
camera_name: hand_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [900.0, 0.0, 319.5, 0.0, 900.0, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.08, 0.05, 0.0005, -0.0003, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [900.0, 0.0, 319.5, 0.0, 0.0, 900.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
