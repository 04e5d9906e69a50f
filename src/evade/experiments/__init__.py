"""Experiments: the runs that train, compare and judge the learners and write tables and figures,
built on the engagement, the environment and the learners.

The runs: the reference engagements (`engagements`), training and the PPO sweep (`training`, `sweep`),
PPO against SAC and DDPG (`compare`), the ES refinement (`refine`), the optimal open-loop escape and
the classical manoeuvres (`optimum`, `manoeuvres`), robustness (`robustness`), export (`export`) and
`evade reproduce` (`reproduce`, its report in `report`). Their edges, once each: every figure
(`figures`), tables (`tables`), the progress display (`progress`), the paper's numbers (`paper`).
I/O, printing and plotting live here and in the CLI, never below."""
