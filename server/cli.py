"""``paintlab serve | db upgrade | db current | apikey create | apikey list | apikey revoke | user create``.

Only the parsers are here: each command's handler is named as ``"server.commands:<function>"`` and loaded
when it runs (:func:`paintlab.cli.load_handler`), so the other ``paintlab`` commands do not load FastAPI,
SQLAlchemy and Alembic.
"""

from __future__ import annotations

import argparse

from store.enums import Role


class ServerCommandError(Exception):
    """A user-facing failure of a server command: printed as one line, exit status 2."""


USER_ERRORS = (ServerCommandError,)
ROLES = [role.value for role in Role]


def _positive_days(text: str) -> float:
    days = float(text)
    if not days > 0 or days == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number of days above 0, got {text}")
    return days


def add_commands(sub) -> None:
    p = sub.add_parser("serve", help="run the REST API server (settings from PAINTLAB_* environment variables)")
    p.add_argument("--host", help="address to listen on (default PAINTLAB_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default PAINTLAB_PORT or 8000)")
    p.add_argument("--processes", type=int, help="server processes sharing the port (default PAINTLAB_PROCESSES "
                                                 "or 1; about one per core)")
    p.set_defaults(run="server.commands:serve")

    db = sub.add_parser("db", help="the server's database schema").add_subparsers(dest="db_command",
                                                                                 metavar="DB_COMMAND")
    p = db.add_parser("upgrade", help="apply the migrations (creates the embedded SQLite database if needed)")
    p.add_argument("--revision", default="head")
    p.set_defaults(run="server.commands:db_upgrade")
    p = db.add_parser("current", help="the database's schema revision and the latest; exit 1 if behind")
    p.set_defaults(run="server.commands:db_current")

    keys = sub.add_parser("apikey", help="API keys for scripts and workers").add_subparsers(dest="apikey_command",
                                                                                           metavar="APIKEY_COMMAND")
    p = keys.add_parser("create", help="create a key (and its user, if new); prints the key once")
    p.add_argument("--name", required=True, help="the user the key belongs to (created if new)")
    p.add_argument("--role", required=True, choices=ROLES)
    p.add_argument("--label", default="cli", help="what the key is for, e.g. worker-3")
    p.add_argument("--scope", action="append", help="restrict the key to this scope (repeat); default: the role's")
    p.add_argument("--expires-days", type=_positive_days, help="the key expires after this many days (> 0; "
                   "without it the key does not expire)")
    p.set_defaults(run="server.commands:apikey_create")
    p = keys.add_parser("list", help="list keys (prefixes, owners, scopes; never the secrets)")
    p.set_defaults(run="server.commands:apikey_list")
    p = keys.add_parser("revoke", help="revoke a key by its prefix")
    p.add_argument("prefix")
    p.set_defaults(run="server.commands:apikey_revoke")

    users = sub.add_parser("user", help="users who log in with a password (the dashboard)").add_subparsers(
        dest="user_command", metavar="USER_COMMAND")
    p = users.add_parser("create", help="create a user with a password (asked for twice, or --password-stdin)")
    p.add_argument("name")
    p.add_argument("--role", required=True, choices=ROLES)
    p.add_argument("--password-stdin", action="store_true", help="read the password from the first line of stdin")
    p.set_defaults(run="server.commands:user_create")
