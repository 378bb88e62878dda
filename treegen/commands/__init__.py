"""Subcommands of the ``treegen`` command line, one module per topic.

Each module defines ``add_commands(subparsers)``, which adds its
subcommands with ``set_defaults(func=handler)``; a handler takes the parsed
arguments and returns an exit code. :func:`treegen.cli.build_parser` finds
the modules here by name, so a topic is added by adding a file.
"""

from __future__ import annotations

import importlib
import pkgutil


def command_modules():
    """The command modules in this package, in name order."""
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"{__name__}.{info.name}")
