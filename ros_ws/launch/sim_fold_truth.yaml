# The main job with ground-truth perception (topofold fold --mode truth): the sim's
# /sim/garment_truth stands in for extraction + tracking, to isolate control and dynamics:
#   topofold launch sim_fold_truth -p sim.seed:=3
description: sim (lockstep) + dynamics on /sim/garment_truth + controller (exits when done)
nodes:
  - name: sim
    module: topofold_sim.node
    parameters: {seed: 0, lockstep: true, lockstep_timeout_s: 30.0, lockstep_gripper: true,
                 robot_base: ""}
  - name: dynamics
    module: topofold_dynamics.node
    parameters: {use_sim_time: true, observed_topic: /sim/garment_truth}
  - name: controller
    module: topofold_control.node
    parameters: {use_sim_time: true, robot_base: "", graph_topic: /topofold/graph,
                 jacobian_wait: true,
                 exit_when_done: true, start_wait_s: 25.0, input_wait_s: 5.0,
                 max_sim_s: 150.0}
    exit_shuts_down: true
