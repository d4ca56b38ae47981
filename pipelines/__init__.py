"""The paper's experiments as re-runnable recipes: `python -m pipelines NAME` (demo, mw50, mw40, openx, vlmbench)."""
