# The controller folding from the sim's ground-truth graph (no perception, no learned model;
# without a dynamics node there is no Jacobian, so the controller runs its fallback law):
#   topofold launch control_truth -p sim.seed:=3
#   topofold topic echo /topofold/fold_status --field stage
description: sim (lockstep) + fold controller on /sim/garment_truth, no perception or dynamics
nodes:
  - name: sim
    module: topofold_sim.node
    parameters: {seed: 0, lockstep: true, robot_base: ""}
  - name: controller
    module: topofold_control.node
    parameters: {use_sim_time: true, robot_base: "", graph_topic: /sim/garment_truth}
