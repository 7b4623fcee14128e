"""Simulated participants and cohorts, and the study-size (power) analysis.

``profile``      the simulated participant's parameters (a TOML file, checked)
``participant``  one simulated person: joystick, dial, perception judgement, SoA answers
``session``      one participant's whole session through the study service and runner
``cohort``       many participants in worker processes, into one database
``bank``         trial outcomes per condition, drawn from simulated trials (for power)
``power``        the share of replicates in which each planned test is significant
"""
