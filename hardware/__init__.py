"""Side effects: the CAN hand, the camera, the rig runner and the simulated rig.

May import :mod:`lmee`; :mod:`lmee` never imports this package (DESIGN.md §3).
"""
