"""Settings: embedded defaults for development, refusals in production."""

from __future__ import annotations

import pytest

from store.settings import SettingsError, get_settings

STRONG = "k" * 12 + "Q7x-9vLm2PzR4tYw8sNc3bHd"


def test_defaults_are_embedded_under_the_data_dir(tmp_path, monkeypatch):
    monkeypatch.delenv("PAINTLAB_DATABASE_URL", raising=False)
    monkeypatch.delenv("PAINTLAB_BLOB_DIR", raising=False)
    monkeypatch.setenv("PAINTLAB_DATA_DIR", str(tmp_path))
    settings = get_settings()
    assert settings.database_url == f"sqlite:///{tmp_path / 'paintlab.db'}"
    assert settings.blob_path == tmp_path / "blobs"
    assert settings.is_sqlite
    assert (settings.host, settings.port) == ("127.0.0.1", 8000)


def test_environment_variables_are_read(tmp_path, monkeypatch):
    monkeypatch.setenv("PAINTLAB_DATABASE_URL", "postgresql+psycopg://lab:s3cret-long@db:5432/paintlab")
    monkeypatch.setenv("PAINTLAB_BLOB_DIR", str(tmp_path / "b"))
    monkeypatch.setenv("PAINTLAB_PORT", "9001")
    settings = get_settings()
    assert not settings.is_sqlite
    assert settings.blob_path == tmp_path / "b"
    assert settings.port == 9001


def test_development_gets_a_random_secret_never_a_fixed_one():
    a, b = get_settings(environment="development"), get_settings(environment="development")
    assert len(a.secret_key.get_secret_value()) >= 32
    assert a.secret_key.get_secret_value() != b.secret_key.get_secret_value()


@pytest.mark.parametrize("secret", ["", "changethis", "short", "a" * 32, "abcd" * 12])
def test_production_refuses_a_missing_or_weak_secret(secret):
    with pytest.raises(SettingsError, match="PAINTLAB_SECRET_KEY"):
        get_settings(environment="production", secret_key=secret)


def test_production_refuses_a_well_known_database_password():
    with pytest.raises(SettingsError, match="PAINTLAB_DATABASE_URL uses a well-known password"):
        get_settings(environment="production", secret_key=STRONG,
                     database_url="postgresql://postgres:postgres@db/paintlab")


def test_production_accepts_strong_settings():
    settings = get_settings(environment="production", secret_key=STRONG,
                            database_url="postgresql://lab:Xk39-ffa0-a9u2@db/paintlab")
    assert settings.environment == "production"


@pytest.mark.parametrize(("overrides", "names"), [
    ({"port": 0}, "PAINTLAB_PORT"),
    ({"database_url": "not a url"}, "PAINTLAB_DATABASE_URL"),
    ({"environment": "staging"}, "PAINTLAB_ENVIRONMENT"),
])
def test_bad_values_name_the_variable(overrides, names):
    with pytest.raises(SettingsError, match=names):
        get_settings(**overrides)
