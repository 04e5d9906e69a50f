"""Independent float64 NumPy/SciPy reference of the engagement (docs/scenario.md), for tests only."""
