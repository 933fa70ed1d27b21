"""`vla-steer demo`, the seed pipeline end to end: its stages (stages) and the page they add up to (page)."""
