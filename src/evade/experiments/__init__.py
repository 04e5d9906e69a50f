"""Experiments: runs built from the engagement (and, later, the learners) that write tables and
figures. I/O and plotting live here and in the CLI, never below."""
