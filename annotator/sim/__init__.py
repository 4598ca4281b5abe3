"""The MuJoCo simulator of the two-arm robot: tasks, scripted teleoperator, rendering and log writing.

Entry point: ``annotator.sim.generate.simulate(SimOptions.parse(...))`` (the ``annotate sim`` verb).
"""
