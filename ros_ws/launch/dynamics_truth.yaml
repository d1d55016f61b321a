# The learned dynamics between the sim's ground truth and the controller: the sim's graph
# stands in for perception (observed_topic), the dynamics node corrects and predicts it and
# publishes the model's deformation Jacobian, and the controller folds on /topofold/graph:
#   topofold launch dynamics_truth -p sim.seed:=3
#   topofold topic echo /topofold/jacobian --field condition_number
description: sim (lockstep) + dynamics (on /sim/garment_truth) + controller, no perception
nodes:
  - name: sim
    module: topofold_sim.node
    parameters: {seed: 0, lockstep: true, robot_base: ""}
  - name: dynamics
    module: topofold_dynamics.node
    parameters: {use_sim_time: true, observed_topic: /sim/garment_truth}
  - name: controller
    module: topofold_control.node
    parameters: {use_sim_time: true, robot_base: "", graph_topic: /topofold/graph}
