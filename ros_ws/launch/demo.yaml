description: >-
  Synthetic sleeve fold (kinematic, no physics) on /topofold/graph and /topofold/fold_status,
  with a listener printing one-line graph summaries: the launcher, topics and bags without
  physics or models (the main job is sim_fold).
nodes:
  - name: graph_demo
    module: topofold.nodes.graph_demo
    parameters: {rate_hz: 30.0, fold_duration_s: 4.0, hold_s: 1.0, wait_for_subscriber_s: 5.0}
    exit_shuts_down: true
