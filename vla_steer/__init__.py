"""Basics every vla-steer package imports downward: errors, files (atomic writes, JSON, run identity),
the look of the HTML pages, executors.

Nothing in here imports interp, sae, steering or rollouts, so each of them can depend on it.
"""
