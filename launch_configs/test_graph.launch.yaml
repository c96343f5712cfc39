# yaml-language-server: $schema=schema/launch.schema.json
# Two test nodes over iceoryx2: a talker whose topic is remapped, and a listener.
#   tjy launch launch_configs/test_graph.launch.yaml
transport: iceoryx2
composition: processes
nodes:
  - node: test_talker
    name: talker
    params: { rate_hz: 10.0, points: 64 }
    remap: { chatter: /test/chatter }
    respawn: true
  - node: test_listener
    name: listener
    params: { topic: /test/chatter }
