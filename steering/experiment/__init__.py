"""Steering experiments: specs (spec, validation), what each condition applies (conditions), the
run over executors (run), reports (report), the effect / success frontier (frontier), and steering
spec files derived from tuning runs (steer_specs)."""
