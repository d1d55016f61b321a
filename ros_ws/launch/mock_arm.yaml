# A mock Panda (topofold_control/nodes/mock_arm.py) in place of a real arm's driver: it
# integrates /velocity_controller/commands into /joint_states and follows /gripper/command.
# It holds its last command as a JointGroupVelocityController does (command_timeout_s 0), so
# in a dry run the cell's command guard is what brakes a controller that died.
#   topofold launch cell --with mock_arm -p camera_bridge.source:=runs/footage/ ...
description: a mock Panda's driver (joint velocities in, joint states out), for dry runs
nodes:
  - name: mock_arm
    module: topofold_control.nodes.mock_arm
    parameters: {rate_hz: 30.0, command_timeout_s: 0.0}
