"""Learners over the environment (PureJaxRL-style: one pure, jitted training function each).

Shared here: networks, checkpoints, progress. Each algorithm's file holds only its algorithm.
Built on evade.environment.
"""
