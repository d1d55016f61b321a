description: >-
  Synthetic sleeve fold (kinematic, no physics) on /topofold/graph and /topofold/fold_status,
  with a listener printing one-line graph summaries. Exercises the launcher, topics and bags
  until the sim_fold profile exists.
nodes:
  - name: graph_demo
    module: topofold.nodes.graph_demo
    parameters: {rate_hz: 30.0, fold_duration_s: 4.0, hold_s: 1.0, wait_for_subscriber_s: 5.0}
    exit_shuts_down: true
