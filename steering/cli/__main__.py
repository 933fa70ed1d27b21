"""`python -m steering.cli`: the `vla-steer` command."""

from steering.cli import main

main()
