"""LeRobot datasets both ways (docs/lerobot.md).

- ``export.export_lerobot``: our shards -> a LeRobot v3.0 / v2.1 dataset folder (``annotate export``).
- ``annotator.sources.lerobot_source``: a LeRobot v3.0 / v2.1 folder read as a log (``annotate ingest``).
- ``features``: which of our columns become which LeRobot features; ``video``: PyAV encode / decode;
  ``stats``: LeRobot's statistics.
"""
