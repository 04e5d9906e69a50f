"""The engagement: scenario config and calibration, pursuer guidance, stepping, termination, metrics.

Built on evade.physics only.
"""
