"""Closed-loop evaluation in the simulator and open-loop metrics on shards (paper, Experiments).

``env`` is the live simulation (PD control at 150 Hz, the grasp rule, cameras), ``online_graph``
builds the Pose-Object Graph live with the graph stage's perception code, ``policies`` holds the
checkpoint policy (hybrid CoT inference) and the scripted and hold references, ``judge`` calls
success and task confusion from the simulator's state, ``closed_loop`` runs the trials
(``annotate eval``), ``metrics`` computes the open-loop metrics (``annotate train``, ``annotate eval
--open-loop``) and ``report`` writes results.json and prints the tables.
"""
