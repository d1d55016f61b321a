# A run of `topofold fold` replayed frame by frame: the run's camera, the controller's actions
# and fold statuses from its bag into the main job's perception and dynamics (extractor between
# folds, tracker in the extractor's order, dynamics), the controller's action of tick t played
# once the replayed graph of frame t is out. The graphs come out as the run's, to the bit, on
# the machine that made it (a debugging tool: change a node's parameter and see what it does
# to the same frames):
#   topofold launch replay --bag runs/latest/bag --record runs/replayed
#   topofold topic echo /topofold/graph --summary
description: a fold run's bag, frame by frame, into extractor -> tracker -> dynamics (needs --bag)
replay: {lockstep_on: /topofold/graph}
nodes:
  - name: extractor
    module: topofold_perception.node
    parameters: {role: extractor, perception: model, extract_when: between_folds,
                 extract_period_s: 1.0, status_wait_s: 5.0,
                 wait_for_subscribers: "tracker,dynamics"}
  - name: tracker
    module: topofold_perception.node
    parameters: {role: tracker, wait_for_extractor: true}
  - name: dynamics
    module: topofold_dynamics.node
