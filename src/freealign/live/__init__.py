"""The live runtime: agents that exchange detections over Eclipse Zenoh (extra ``live``).

:mod:`freealign.live.topics` (key expressions and the JSON payloads a node publishes) needs only
the core; the node, the replay driver and the live view import ``zenoh`` when they start.
"""
