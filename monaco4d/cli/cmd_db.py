"""``monaco4d db``: leaderboard database migrations (Alembic, shipped inside the package)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    for name, help_text in (("upgrade", "migrate to the newest schema (or --revision)"),
                            ("current", "print the schema revision of the database"),
                            ("downgrade", "migrate down to --revision")):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--db", metavar="URL", help="database URL (default: MONACO4D_LB_DB_URL or the serve default)")
        p.add_argument("--data", metavar="DIR", help=argparse.SUPPRESS)
        p.add_argument("--revision", default="head" if name == "upgrade" else None, required=name == "downgrade")


def run(args: argparse.Namespace) -> int:
    from leaderboard import db
    from monaco4d.cli.cmd_serve import settings_from_args
    from monaco4d.errors import Monaco4DError

    settings = settings_from_args(args)
    url = settings.db_url
    try:
        if args.db_command == "upgrade":
            if settings.is_sqlite:
                from pathlib import Path

                Path(url.split("///", 1)[-1]).parent.mkdir(parents=True, exist_ok=True)
            db.upgrade(url, args.revision)
            print(f"{url}: at revision {db.current_revision(url)}")
        elif args.db_command == "downgrade":
            db.downgrade(url, args.revision)
            print(f"{url}: at revision {db.current_revision(url)}")
        else:
            print(db.current_revision(url) or "(empty)")
    except Exception as err:  # connection refused, bad URL...: one line, not a traceback
        if isinstance(err, Monaco4DError):
            raise
        raise Monaco4DError(f"{url}: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}") from None
    return 0
