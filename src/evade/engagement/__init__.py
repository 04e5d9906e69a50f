"""The engagement: scenario config and calibration (`config`, `scenario`), pursuer guidance,
stepping and termination (`dynamics`), the objective (`outcome`: the escape verdict, the paper's
ranking, R_f), open-loop command schedules (`schedule`), the plain simulator and its metrics
(`simulate`), and the optimal open-loop escape (`optimize`).

Built on evade.physics only.
"""
