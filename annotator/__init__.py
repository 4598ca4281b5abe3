"""graphcot-annotator: teleoperation logs in, GraphCoT-VLA training data out."""

__version__ = "0.1.0"
