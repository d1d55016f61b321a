# Perception and dynamics on a camera, a video, an image folder or a recorded run: camera
# topics in, observed and corrected graphs, tracks and predictions out.
#   topofold launch perception -p camera_bridge.source:=runs/footage/ \
#       -p camera_bridge.calibration:=ros_ws/config/sim_camera.yaml
#   topofold launch perception -p camera_bridge.source:=/dev/video0 \
#       -p '*.calibration:=camera.yaml'      # a real camera (topofold calibrate): the bridge
#                                            # rectifies, extractor and tracker take its table
#   topofold launch perception --bag runs/latest/bag          # replay a run of topofold fold
#   topofold topic echo /topofold/graph --summary
# The extractor needs the learned half (topofold_perception.infer, `topofold train perception`);
# without it, it exits with an error saying so.
description: camera bridge (or --bag) -> extractor -> tracker -> dynamics
nodes:
  - name: camera_bridge
    module: topofold_perception.node
    parameters: {role: camera_bridge, source: "", calibration: ros_ws/config/sim_camera.yaml,
                 rate_hz: 30.0, loop: false}
    replaced_by_bag: true
  - name: extractor
    module: topofold_perception.node
    parameters: {role: extractor, perception: model, extract_period_s: 1.0, calibration: ""}
  - name: tracker
    module: topofold_perception.node
    parameters: {role: tracker, calibration: ""}
  - name: dynamics
    module: topofold_dynamics.node
