"""``paintlab serve | db upgrade | db current | apikey create | apikey list | apikey revoke | user create``.

Heavy imports (FastAPI, SQLAlchemy, Alembic) happen inside the commands, so the other
``paintlab`` commands start as fast as before.
"""

from __future__ import annotations

import argparse
import sys


class ServerCommandError(Exception):
    """A user-facing failure of a server command: printed as one line, exit status 2."""


USER_ERRORS = (ServerCommandError,)


def _settings(**overrides):
    from store.settings import SettingsError, get_settings

    try:
        return get_settings(**overrides)
    except SettingsError as error:
        raise ServerCommandError(str(error)) from None


def _engine_checked(settings):
    from server.app import DatabaseUnreachable, check_database
    from store.db import SchemaError, make_engine

    engine = make_engine(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s)
    try:
        check_database(engine)
    except (SchemaError, DatabaseUnreachable) as error:
        engine.dispose()
        raise ServerCommandError(str(error)) from None
    return engine


def _serve(args) -> int:
    from server.app import create_app
    from server.serving import ServerProcessFailed, serve, serve_processes

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("processes", args.processes))
                 if v is not None}
    settings = _settings(**overrides)
    engine = _engine_checked(settings)
    banner = (f"paintlab serving http://{settings.host}:{settings.port}/ (API under /api/v1, docs at /docs; "
              f"{settings.processes} process{'es' if settings.processes > 1 else ''}; Ctrl-C stops)")
    log_level = "info" if args.verbose else "warning"
    if settings.processes > 1:
        engine.dispose()  # each process opens its own
        try:
            serve_processes(settings, processes=settings.processes, log_level=log_level,
                            on_ready=lambda: print(banner, flush=True))
        except OSError as error:
            raise ServerCommandError(f"cannot listen on {settings.host}:{settings.port}: {error.strerror}") from None
        except ServerProcessFailed as error:
            raise ServerCommandError(str(error)) from None
        return 0
    app = create_app(settings, engine=engine)
    print(banner, flush=True)
    serve(app, host=settings.host, port=settings.port, log_level=log_level)
    return 0


def _db_upgrade(args) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from store.db import head_revision, upgrade

    settings = _settings()
    try:
        upgrade(settings.database_url, args.revision)
    except SQLAlchemyError as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["failed"])[0]
        raise ServerCommandError(f"cannot upgrade the database: {reason}") from None
    print(f"database schema at {args.revision if args.revision != 'head' else head_revision()}")
    return 0


def _db_current(args) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from store.db import current_revision, head_revision, make_engine, sqlite_file_missing

    settings = _settings()
    missing = sqlite_file_missing(settings.database_url)
    if missing is not None:
        print(f"there is no database at {missing} yet: run `paintlab db upgrade` to create it")
        return 1
    engine = make_engine(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s)
    try:
        current = current_revision(engine)
    except SQLAlchemyError as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["failed"])[0]
        raise ServerCommandError(f"cannot reach the database: {reason}") from None
    finally:
        engine.dispose()
    head = head_revision()
    state = "current" if current == head else "behind: run `paintlab db upgrade`"
    print(f"database {engine.url.render_as_string(hide_password=True)}: revision {current or 'none'}, "
          f"latest {head} ({state})")
    return 0 if current == head else 1


def _apikey_create(args) -> int:
    import datetime as dt

    from server.auth import AuthError, create_api_key, get_or_create_user
    from store.db import session_scope, utcnow

    engine = _engine_checked(_settings())
    try:
        with session_scope(engine) as session:
            user = get_or_create_user(session, name=args.name, role=args.role)
            if user.role != args.role:
                raise AuthError(f"user {args.name!r} exists with role {user.role!r}, not {args.role!r}")
            expires = utcnow() + dt.timedelta(days=args.expires_days) if args.expires_days is not None else None
            row, key = create_api_key(session, owner=user, name=args.label, scopes=args.scope or None,
                                      expires_at=expires)
            summary = f"API key {row.prefix} ({args.label}) for {user.name}, role {user.role}: {', '.join(row.scopes)}"
    except AuthError as error:
        raise ServerCommandError(str(error)) from None
    finally:
        engine.dispose()
    print(summary, file=sys.stderr)
    print("the key is shown only now; store it safely:", file=sys.stderr)
    print(key, flush=True)
    return 0


def _apikey_list(args) -> int:
    from sqlalchemy import select

    from store.db import session_scope
    from store.models import ApiKey

    engine = _engine_checked(_settings())
    try:
        with session_scope(engine) as session:
            for row in session.scalars(select(ApiKey).order_by(ApiKey.id)):
                state = f"revoked {row.revoked_at:%Y-%m-%d}" if row.revoked_at else "active"
                print(f"{row.prefix}  {row.owner.name:<20} {row.owner.role:<10} {row.name:<16} {state:<18} "
                      f"{' '.join(row.scopes)}")
    finally:
        engine.dispose()
    return 0


def _apikey_revoke(args) -> int:
    from server.auth import AuthError, revoke_api_key
    from store.db import session_scope

    engine = _engine_checked(_settings())
    try:
        with session_scope(engine) as session:
            row = revoke_api_key(session, prefix=args.prefix)
            print(f"API key {row.prefix} of {row.owner.name} revoked")
    except AuthError as error:
        raise ServerCommandError(str(error)) from None
    finally:
        engine.dispose()
    return 0


def _read_password(args) -> str:
    """The new password: one line of stdin with --password-stdin, else typed twice at a prompt."""
    import getpass

    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        if not sys.stdin.isatty():
            raise ServerCommandError("no terminal to ask for a password on: pipe it in with --password-stdin")
        password = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != password:
            raise ServerCommandError("the two passwords differ; nothing was changed")
    if len(password) < 8:
        raise ServerCommandError("a password is at least 8 characters")
    return password


def _user_create(args) -> int:
    from sqlalchemy import select

    from server.auth import AuthError, get_or_create_user, hash_password
    from store.db import session_scope
    from store.models import User

    password = _read_password(args)
    engine = _engine_checked(_settings())
    try:
        with session_scope(engine) as session:
            if session.scalar(select(User).where(User.name == args.name)) is not None:
                raise AuthError(f"user {args.name!r} exists already")
            user = get_or_create_user(session, name=args.name, role=args.role)
            user.password_hash = hash_password(password)
    except AuthError as error:
        raise ServerCommandError(str(error)) from None
    finally:
        engine.dispose()
    print(f"user {args.name} created, role {args.role}; they log in at POST /api/v1/login (or the dashboard)")
    return 0


ROLES = ("viewer", "designer", "technician", "admin")  # server.auth.ROLES, repeated to keep imports light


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
    p.set_defaults(run=_serve)

    db = sub.add_parser("db", help="the server's database schema").add_subparsers(dest="db_command",
                                                                                 metavar="DB_COMMAND")
    p = db.add_parser("upgrade", help="apply the migrations (creates the embedded SQLite database if needed)")
    p.add_argument("--revision", default="head")
    p.set_defaults(run=_db_upgrade)
    p = db.add_parser("current", help="the database's schema revision and the latest; exit 1 if behind")
    p.set_defaults(run=_db_current)

    keys = sub.add_parser("apikey", help="API keys for scripts and workers").add_subparsers(dest="apikey_command",
                                                                                           metavar="APIKEY_COMMAND")
    p = keys.add_parser("create", help="create a key (and its user, if new); prints the key once")
    p.add_argument("--name", required=True, help="the user the key belongs to (created if new)")
    p.add_argument("--role", required=True, choices=ROLES)
    p.add_argument("--label", default="cli", help="what the key is for, e.g. worker-3")
    p.add_argument("--scope", action="append", help="restrict the key to this scope (repeat); default: the role's")
    p.add_argument("--expires-days", type=_positive_days, help="the key expires after this many days (> 0; "
                   "without it the key does not expire)")
    p.set_defaults(run=_apikey_create)
    p = keys.add_parser("list", help="list keys (prefixes, owners, scopes; never the secrets)")
    p.set_defaults(run=_apikey_list)
    p = keys.add_parser("revoke", help="revoke a key by its prefix")
    p.add_argument("prefix")
    p.set_defaults(run=_apikey_revoke)

    users = sub.add_parser("user", help="users who log in with a password (the dashboard)").add_subparsers(
        dest="user_command", metavar="USER_COMMAND")
    p = users.add_parser("create", help="create a user with a password (asked for twice, or --password-stdin)")
    p.add_argument("name")
    p.add_argument("--role", required=True, choices=ROLES)
    p.add_argument("--password-stdin", action="store_true", help="read the password from the first line of stdin")
    p.set_defaults(run=_user_create)
