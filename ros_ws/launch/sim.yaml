# The simulated bench alone, free-running at wall pace (no controller needed):
#   topofold launch sim -p sim.seed:=3
#   topofold topic echo /sim/garment_truth --summary
description: PyBullet bench (jacket, Panda, overhead camera) free-running, arm holding still
nodes:
  - name: sim
    module: topofold_sim.node
    parameters: {seed: 0, lockstep: false, robot_base: ""}
