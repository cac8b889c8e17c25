"""The ``quaketag`` command line: one entry point, one sub-command per job.

Sub-commands import their modules lazily so that, for example, the service
starts without the simulator's optional OpenSees dependency installed, and the
pipeline's commands (:mod:`cli.offline`) without the service's
(:mod:`cli.online`). Bad input ends with exit status 2 and one line on stderr
naming the problem.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from cli import offline, online
from cli.common import CliError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quaketag", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    offline.add_commands(sub)
    online.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (CliError, ValueError) as exc:
        print(f"quaketag {args.command}: {exc}", file=sys.stderr)
        return 2
