"""Learners over the environment (PureJaxRL-style: one pure, jitted training function each).

Shared here: the configs' common base and the eq. 14 schedule (`config`, `common`), networks,
checkpoints, the replay buffer and the off-policy machinery (`replay`, `offpolicy`), the deterministic
policy flight (`flight`) and the learner registry with `load_agent` (`registry`). Each algorithm's
file (`ppo`, `sac`, `ddpg`, `es`) holds only its algorithm.
Built on evade.environment.
"""
