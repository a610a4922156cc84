"""The schema comes from the migrations; the app refuses a database behind them and says how to upgrade."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text

from paintlab.cli import main
from server.app import create_app
from store import db
from store.models import Base
from store.settings import get_settings

TABLES = {"materials", "material_tags", "fitted_models", "artifacts", "users", "api_keys"}


@pytest.fixture
def fresh_url(backend, new_database) -> str:
    return new_database(backend)


def test_models_and_migrations_agree_and_downgrade_works(fresh_url):
    db.upgrade(fresh_url)
    engine = db.make_engine(fresh_url)
    try:
        assert TABLES <= set(inspect(engine).get_table_names())
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            assert compare_metadata(context, Base.metadata) == []
        assert db.check_schema(engine) == db.head_revision()
        db.downgrade(fresh_url, "base")
        assert TABLES.isdisjoint(inspect(engine).get_table_names())
        db.upgrade(fresh_url)
        assert db.current_revision(engine) == db.head_revision()
    finally:
        engine.dispose()


def test_app_refuses_an_empty_database_and_says_how_to_upgrade(fresh_url, tmp_path):
    if fresh_url.startswith("sqlite"):  # an existing but empty SQLite file
        db.make_engine(fresh_url).connect().close()
    settings = get_settings(database_url=fresh_url, data_dir=tmp_path)
    with pytest.raises(db.SchemaError, match=r"no paintlab schema .*run `paintlab db upgrade`"):
        create_app(settings)


def test_app_refuses_a_schema_behind_the_latest(fresh_url, tmp_path):
    db.upgrade(fresh_url, "0001")
    head = db.head_revision()
    with pytest.raises(db.SchemaError, match=rf"at revision 0001, behind the latest {head}: run `paintlab db upgrade`"):
        create_app(get_settings(database_url=fresh_url, data_dir=tmp_path))


def test_app_refuses_a_schema_newer_than_the_code(fresh_url, tmp_path):
    db.upgrade(fresh_url)
    engine = db.make_engine(fresh_url)
    with engine.begin() as connection:
        connection.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    engine.dispose()
    with pytest.raises(db.SchemaError, match="newer than the code"):
        create_app(get_settings(database_url=fresh_url, data_dir=tmp_path))


def test_missing_sqlite_file_is_not_created_by_the_check(tmp_path):
    path = tmp_path / "nothing-here.db"
    with pytest.raises(db.SchemaError, match="no database at .* run `paintlab db upgrade`"):
        create_app(get_settings(database_url=f"sqlite:///{path}", data_dir=tmp_path))
    assert not path.exists()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    url = f"sqlite:///{tmp_path / 'sub' / 'paintlab.db'}"
    db.upgrade(url)  # creates the directory
    engine = db.make_engine(url)
    with engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()


def test_cli_db_upgrade_then_serve_check(fresh_url, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PAINTLAB_DATABASE_URL", fresh_url)
    monkeypatch.setenv("PAINTLAB_DATA_DIR", str(tmp_path))
    if fresh_url.startswith("sqlite"):
        db.make_engine(fresh_url).connect().close()
    assert main(["serve"]) == 2
    assert "run `paintlab db upgrade`" in capsys.readouterr().err
    assert main(["db", "current"]) == 1
    assert "behind: run `paintlab db upgrade`" in capsys.readouterr().out
    assert main(["db", "upgrade"]) == 0
    assert f"database schema at {db.head_revision()}" in capsys.readouterr().out
    assert main(["db", "current"]) == 0
