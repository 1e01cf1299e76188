"""Record every key of a run to MCAP and replay it: ``reflexnav record`` and ``reflexnav replay``.

A recording holds the payloads exactly as they were published (schema-v2
frames, msgpack messages, the ROS bridges' serialised messages), one MCAP
channel per key, with a schema name per message type, so a run on the real
robot replays into the scorers and fusion at a desk, and Foxglove or
rosbag2's MCAP tools can open the file (ROS 1 channels carry their message
definitions).
"""
