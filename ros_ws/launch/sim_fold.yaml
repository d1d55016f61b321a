# The main job's node graph (topofold fold, README): the sim in lockstep, the learned
# perception (extractor between folds + tracker on every frame), the dynamics (f_feedback,
# f_forward, J_f) and the fold controller, which exits when the fold is done:
#   topofold launch sim_fold -p sim.seed:=3 --record runs/fold3/bag
#   topofold launch sim_fold -p controller.open_loop:=true     # the open-loop baseline
#   topofold topic echo /topofold/fold_status --field stage
description: sim (lockstep) + extractor + tracker + dynamics + controller, full perception
nodes:
  - name: sim
    module: topofold_sim.node
    parameters: {seed: 0, lockstep: true, lockstep_timeout_s: 30.0, lockstep_gripper: true,
                 robot_base: ""}
  - name: extractor
    module: topofold_perception.node
    parameters: {role: extractor, perception: model, use_sim_time: true,
                 extract_when: between_folds, extract_period_s: 1.0, status_wait_s: 5.0,
                 wait_for_subscribers: "tracker,dynamics"}
  - name: tracker
    module: topofold_perception.node
    parameters: {role: tracker, use_sim_time: true, wait_for_extractor: true}
  - name: dynamics
    module: topofold_dynamics.node
    parameters: {use_sim_time: true}
  - name: controller
    module: topofold_control.node
    parameters: {use_sim_time: true, robot_base: "", graph_topic: /topofold/graph,
                 jacobian_wait: true,
                 exit_when_done: true, start_wait_s: 25.0, input_wait_s: 5.0,
                 max_sim_s: 150.0}
    exit_shuts_down: true
