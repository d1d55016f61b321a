# A real cell: a calibrated camera, the learned perception and dynamics, and the fold
# controller as a free-running 30 Hz servo on wall time (no sim, no lockstep). The arm is the
# robot's own driver: a JointGroupVelocityController named velocity_controller taking
# /velocity_controller/commands (7 rad/s) and publishing /joint_states, and a gripper driver
# taking /gripper/command (Bool); `--with mock_arm` stands a mock Panda in for both, for a dry
# run on footage. The controller's commands go through the command guard
# (/topofold/velocity_commands -> /velocity_controller/commands): a JointGroupVelocityController
# holds its last command, and the guard brakes the arm to rest when the controller stops
# sending (a crash, a kill, a hang: no command for command_guard.timeout_s, 0.25 s).
#   topofold launch cell -p camera_bridge.source:=/dev/video0 -p '*.calibration:=camera.yaml' \
#       -p controller.robot_base:=robot.yaml                 # topofold calibrate (README)
#       -p 'controller.workspace_lo:=[-0.4, -0.3, 0.0]' -p 'controller.workspace_hi:=[0.4, 0.4, 0.4]'
#                                                            # the grasp point's box on your table
#   topofold control pause | resume | stop                   # the operator
#   topofold launch cell --with mock_arm -p camera_bridge.source:=runs/footage/ \
#       -p '*.calibration:=ros_ws/config/sim_camera.yaml' -p camera_bridge.loop:=true
#   topofold topic echo /topofold/fold_status --field stage
description: camera bridge -> extractor -> tracker -> dynamics -> controller (free-running) -> command guard, a real arm's driver
nodes:
  - name: camera_bridge
    module: topofold_perception.node
    parameters: {role: camera_bridge, source: "", calibration: "", rate_hz: 30.0, loop: false}
  - name: extractor
    module: topofold_perception.node
    parameters: {role: extractor, perception: model, calibration: "",
                 extract_when: between_folds, extract_period_s: 1.0,
                 wait_for_subscribers: "tracker,dynamics"}
  - name: tracker
    module: topofold_perception.node
    parameters: {role: tracker, calibration: ""}
  - name: dynamics
    module: topofold_dynamics.node
  - name: command_guard
    module: topofold_control.nodes.command_guard
    parameters: {input_topic: /topofold/velocity_commands,
                 output_topic: /velocity_controller/commands, timeout_s: 0.25}
  - name: controller
    module: topofold_control.node
    parameters: {tick_timer: true, robot_base: "", graph_topic: /topofold/graph,
                 command_topic: /topofold/velocity_commands,
                 exit_when_done: true, start_wait_s: 25.0, empty_close_s: 1.0}
    exit_shuts_down: true
