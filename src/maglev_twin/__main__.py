"""`python -m maglev_twin` runs the CLI."""

from .cli import entry

entry()
