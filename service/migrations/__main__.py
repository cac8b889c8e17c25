"""``python -m service.migrations``: Alembic commands on the configured database."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from alembic import command

from service.migrations import alembic_config


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.migrations", description=__doc__)
    parser.add_argument("--database-url", help="default: QUAKETAG_DATABASE_URL or the SQLite file")
    sub = parser.add_subparsers(dest="command", required=True)
    up = sub.add_parser("upgrade")
    up.add_argument("revision", nargs="?", default="head")
    down = sub.add_parser("downgrade")
    down.add_argument("revision")
    sub.add_parser("current")
    rev = sub.add_parser("revision")
    rev.add_argument("-m", "--message", required=True)
    rev.add_argument("--autogenerate", action="store_true")
    args = parser.parse_args(argv)

    url = args.database_url
    if url is None:
        from service.settings import Settings

        url = Settings().database_url
    config = alembic_config(url)
    if args.command == "upgrade":
        command.upgrade(config, args.revision)
    elif args.command == "downgrade":
        command.downgrade(config, args.revision)
    elif args.command == "current":
        command.current(config, verbose=True)
    else:
        command.revision(config, message=args.message, autogenerate=args.autogenerate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
