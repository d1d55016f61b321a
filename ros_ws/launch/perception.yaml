# Perception on a camera, a video or an image folder: camera topics in, graphs and tracks out.
#   topofold launch perception -p camera_bridge.source:=runs/footage/ \
#       -p camera_bridge.calibration:=ros_ws/config/sim_camera.yaml
#   topofold topic echo /topofold/graph/observed --field nodes
# The extractor needs the learned half (topofold_perception.infer, `topofold train perception`);
# without it, it exits with an error saying so. See perception_truth for the sim's ground truth.
description: camera bridge (folder/video/V4L2 + calibration) -> extractor -> tracker
nodes:
  - name: camera_bridge
    module: topofold_perception.node
    parameters: {role: camera_bridge, source: "", calibration: ros_ws/config/sim_camera.yaml,
                 rate_hz: 30.0, loop: false}
  - name: extractor
    module: topofold_perception.node
    parameters: {role: extractor, perception: model, extract_period_s: 1.0}
  - name: tracker
    module: topofold_perception.node
    parameters: {role: tracker}
