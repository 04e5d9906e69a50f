"""Physics of the engagement: constants, atmosphere, gravity, frames, vehicle forces, integrator.

Pure functions of arrays; nothing here knows about engagements, learners or I/O.
"""
