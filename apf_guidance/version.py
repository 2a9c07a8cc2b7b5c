"""The installed package's version, and the ``--version`` option every command line shares.

Read from the package metadata only when asked, so that building a parser stays free of imports.
"""

from __future__ import annotations

import argparse


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("apf-guidance")
    except PackageNotFoundError:
        return "unknown (not installed; pip install -e .)"


class VersionAction(argparse.Action):
    """``--version``: print ``PROG VERSION`` and exit 0."""

    def __init__(self, option_strings, dest, **kw) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print the version and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"{parser.prog} {version()}")
        parser.exit()
