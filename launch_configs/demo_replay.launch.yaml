# yaml-language-server: $schema=schema/launch.schema.json
# Replays the shipped test-world drive into the graph over iceoryx2 (the pipeline nodes
# join this file as they land).
#   tjy launch launch_configs/demo_replay.launch.yaml
transport: iceoryx2
bag_play: { path: bags/demo_drive, rate: 1.0 }
nodes: []
