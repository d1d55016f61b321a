# The live node graph in the Foxglove app (RViz is not on PyPI): start it beside any profile,
#   ./run launch sim_fold &  ./run launch foxglove
# then in Foxglove: Open connection -> Foxglove WebSocket -> ws://localhost:8765.
# Images, /topofold/markers (3D) and joint states as ROS messages; TopoFold's JSON payloads
# with their JSON Schemas (plot /topofold/graph.nodes[0].p[0]); /clock as the time.
description: the Foxglove WebSocket bridge (ws://localhost:8765) for a running node graph
nodes:
  - name: foxglove_bridge
    module: topofold.ros.foxglove_bridge
    parameters: {use_sim_time: true, port: 8765}
