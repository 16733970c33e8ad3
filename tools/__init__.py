"""Diagnostics a user runs on their own policies, models and runs: `python -m tools.<name> --help`
from the repository root (tools/README.md lists them). Not installed with the package."""
