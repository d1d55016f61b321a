# Two demo nodes on /chatter: the smallest graph that shows launch, logging and discovery work.
#   topofold launch talk_listen
#   topofold launch talk_listen -p talker.rate_hz:=20
description: demo talker and listener on /chatter (checks that launch and DDS discovery work)
nodes:
  - name: talker
    module: topofold.nodes.demo_talker
    parameters:
      rate_hz: 2.0
  - name: listener
    module: topofold.nodes.demo_listener
