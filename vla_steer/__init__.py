"""Basics every vla-steer package imports downward: errors, atomic files and run identity, executors.

Nothing in here imports interp, sae, steering or rollouts, so each of them can depend on it.
"""
