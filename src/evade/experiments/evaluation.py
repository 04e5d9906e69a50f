"""Transitional: the names that lived here now live in evade.learners.registry (the learners, Agent,
load_agent, run domains), evade.learners.flight (the policy flights) and evade.engagement.outcome
(the ranking). Removed once every caller imports them from there."""

from evade.engagement.outcome import rank as outcome_rank  # noqa: F401
from evade.learners.flight import evaluate_batch, evaluate_params, fly_agent  # noqa: F401
from evade.learners.registry import (  # noqa: F401
    DOMAIN_FILENAME, LEARNERS, Agent, algo_name, config_from_dict, load_agent, run_domain, write_run_domain)
