"""Command-line pieces several commands share, light to import (argparse only: the CLI starts
before any service module is imported)."""

from __future__ import annotations

import argparse

__all__ = ["ScenarioAction"]


class ScenarioAction(argparse.Action):
    """``--scenario``, remembering that it was given (it has a default; ``--system`` is the
    other kind of run)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.scenario_given = True
