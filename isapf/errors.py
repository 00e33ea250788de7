"""Errors of input files, below every module that reads one."""

from __future__ import annotations


class ScenarioError(ValueError):
    """A scenario (or fault plan) that cannot be used; the message names the file and the
    field."""
