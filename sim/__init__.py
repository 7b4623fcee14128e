"""MuJoCo twin of the SoA Lab robot: a Kinova Gen3 (7 DOF) with a Robotiq 2F-85 gripper.

Modules: ``sim.tasks`` (objects, goals, start pose; pure data), ``sim.scene`` (the
MjSpec scene), ``sim.cartesian`` (TCP velocity controller), ``sim.twin`` (the
simulation the control loop drives), ``sim.menagerie`` (model loading) and
``sim.errors``. Importing ``sim`` itself does not import MuJoCo.
"""
