"""The bodies of the server's commands (``server.cli`` registers them by name, so that the other ``paintlab``
commands do not load FastAPI, SQLAlchemy and Alembic to start)."""

from __future__ import annotations

import datetime as dt
import getpass
import sys

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from server import serving
from server.app import DatabaseUnreachable, check_database, create_app
from server.auth import AuthError, create_api_key, get_or_create_user, hash_password, revoke_api_key
from server.cli import ServerCommandError
from store.db import (
    SchemaError,
    current_revision,
    head_revision,
    make_engine,
    session_scope,
    sqlite_file_missing,
    upgrade,
    utcnow,
)
from store.models import ApiKey, User
from store.settings import SettingsError, get_settings


def checked_settings(**overrides):
    """The settings, or a one-line command error naming the bad variable."""
    try:
        return get_settings(**overrides)
    except SettingsError as error:
        raise ServerCommandError(str(error)) from None


def checked_engine(settings):
    """An engine on a reachable database at the latest schema, or a one-line command error."""
    engine = make_engine(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s)
    try:
        check_database(engine)
    except (SchemaError, DatabaseUnreachable) as error:
        engine.dispose()
        raise ServerCommandError(str(error)) from None
    return engine


def serve(args) -> int:
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("processes", args.processes))
                 if v is not None}
    settings = checked_settings(**overrides)
    engine = checked_engine(settings)
    banner = (f"paintlab serving http://{settings.host}:{settings.port}/ (API under /api/v1, docs at /docs; "
              f"{settings.processes} process{'es' if settings.processes > 1 else ''}; Ctrl-C stops)")
    log_level = "info" if args.verbose else "warning"
    if settings.processes > 1:
        engine.dispose()  # each process opens its own
        try:
            serving.serve_processes(settings, processes=settings.processes, log_level=log_level,
                                    on_ready=lambda: print(banner, flush=True))
        except OSError as error:
            raise ServerCommandError(f"cannot listen on {settings.host}:{settings.port}: {error.strerror}") from None
        except serving.ServerProcessFailed as error:
            raise ServerCommandError(str(error)) from None
        return 0
    app = create_app(settings, engine=engine)
    print(banner, flush=True)
    serving.serve(app, host=settings.host, port=settings.port, log_level=log_level)
    return 0


def db_upgrade(args) -> int:
    settings = checked_settings()
    try:
        upgrade(settings.database_url, args.revision)
    except SQLAlchemyError as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["failed"])[0]
        raise ServerCommandError(f"cannot upgrade the database: {reason}") from None
    print(f"database schema at {args.revision if args.revision != 'head' else head_revision()}")
    return 0


def db_current(args) -> int:
    settings = checked_settings()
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


def apikey_create(args) -> int:
    engine = checked_engine(checked_settings())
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


def apikey_list(args) -> int:
    engine = checked_engine(checked_settings())
    try:
        with session_scope(engine) as session:
            for row in session.scalars(select(ApiKey).order_by(ApiKey.id)):
                state = f"revoked {row.revoked_at:%Y-%m-%d}" if row.revoked_at else "active"
                print(f"{row.prefix}  {row.owner.name:<20} {row.owner.role:<10} {row.name:<16} {state:<18} "
                      f"{' '.join(row.scopes)}")
    finally:
        engine.dispose()
    return 0


def apikey_revoke(args) -> int:
    engine = checked_engine(checked_settings())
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


def user_create(args) -> int:
    password = _read_password(args)
    engine = checked_engine(checked_settings())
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
