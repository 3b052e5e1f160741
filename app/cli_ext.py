"""Subcommands added by later parts of lisc (simulation, study, server)."""
from __future__ import annotations


def register(sub) -> None:
    """Add further subcommands to the ``lisc`` parser."""
