"""The paper's published tables (1-7), transcribed in evade/data/paper_tables.json (a copy of
shared/data/paper_tables.json), for every "paper beside ours" column."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources


@lru_cache(maxsize=1)
def paper_tables() -> dict:
    return json.loads(resources.files("evade.data").joinpath("paper_tables.json").read_text())


NO_MANOEUVRE_EVASION_M = 0.2
"""The paper's evasion distance without manoeuvre (its Fig. 4b and text)."""
