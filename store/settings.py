"""Configuration of the server processes, read from ``PAINTLAB_*`` environment variables.

One :class:`Settings` per process, built by :func:`get_settings`. Development defaults
are embedded (SQLite and blobs under the data directory); production
(``PAINTLAB_ENVIRONMENT=production``) refuses to start on a missing or weak secret or a
database URL with a well-known password.
"""

from __future__ import annotations

import math
import os
import secrets
from collections import Counter
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

WEAK_SECRETS = frozenset({"", "changethis", "changeme", "secret", "password", "paintlab", "development"})
WEAK_DB_PASSWORDS = frozenset({"postgres", "password", "changethis", "changeme", "paintlab", "secret"})


class SettingsError(ValueError):
    """The configuration is incomplete or unsafe; the message names the variable."""


def default_data_dir() -> Path:
    """``$XDG_DATA_HOME/paintlab``, else ``~/.local/share/paintlab``."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "paintlab"


MIN_SECRET_BITS = 100  # by _entropy_bits: 32 random hex digits give ~115, 32 x 'a' 0, 'abcd' repeated 64


def _entropy_bits(secret: str) -> float:
    """An upper estimate of a secret's entropy from its own character frequencies (32 x 'a' has 0 bits).

    A random 32-character token_urlsafe has about 150 bits by this measure; a repeated or
    dictionary-like string of that length far fewer.
    """
    counts = Counter(secret)
    return -sum(n * math.log2(n / len(secret)) for n in counts.values())


class Settings(BaseSettings):
    """Server settings. Each field is read from ``PAINTLAB_<FIELD>`` (upper case)."""

    model_config = SettingsConfigDict(env_prefix="PAINTLAB_", extra="ignore", frozen=True)

    environment: Literal["development", "test", "production"] = "development"
    data_dir: Path = Field(default_factory=default_data_dir, description="root of the embedded defaults")
    database_url: str = Field(default="", description="SQLAlchemy URL; default sqlite:///<data_dir>/paintlab.db")
    blob_dir: Path | None = Field(default=None, description="content-addressed blob store; default <data_dir>/blobs")
    secret_key: SecretStr = Field(default=SecretStr(""), description="signs browser sessions; required in production")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    processes: int = Field(default=1, ge=1, le=64, description="server processes sharing the port (`paintlab "
                           "serve`); about one per core")
    max_upload_bytes: int = Field(default=64 * 2**30, gt=0, description="largest artifact upload accepted")
    body_timeout_s: float = Field(default=15.0, gt=0, le=600, description="how long a client has to send a "
                                  "JSON request's whole body (408 after; uploads stream under their own limit)")
    db_connect_timeout_s: float = Field(default=5.0, gt=0)
    check_schema: bool = Field(default=True, description="refuse to start on a schema behind the migrations")
    rig_monitor: bool = Field(default=False, description="watch every rig daemon: events, measurement state")
    rig_timeout_s: float = Field(default=3.0, gt=0, description="how long a rig daemon has to answer a command")
    auth_cache_s: float = Field(default=5.0, ge=0, le=300, description="how long a checked API key is trusted "
                                "without reading it again (a revocation elsewhere takes up to this long; 0: off)")

    @field_validator("database_url")
    @classmethod
    def _parse_url(cls, value: str) -> str:
        if value:
            try:
                make_url(value)
            except ArgumentError as error:
                raise ValueError(f"PAINTLAB_DATABASE_URL is not a database URL: {error}") from None
        return value

    @model_validator(mode="after")
    def _defaults_and_safety(self) -> Settings:
        # frozen model: fill derived defaults through object.__setattr__ once, here.
        if not self.database_url:
            object.__setattr__(self, "database_url", f"sqlite:///{self.data_dir / 'paintlab.db'}")
        if self.blob_dir is None:
            object.__setattr__(self, "blob_dir", self.data_dir / "blobs")
        if self.environment == "production":
            secret = self.secret_key.get_secret_value()
            if secret.lower() in WEAK_SECRETS or len(secret) < 32 or _entropy_bits(secret) < MIN_SECRET_BITS:
                raise SettingsError("PAINTLAB_SECRET_KEY must be set to a random string of at least 32 characters "
                                    "in production (e.g. python -c 'import secrets; print(secrets.token_urlsafe(48))')")
            password = make_url(self.database_url).password
            if password is not None and str(password).lower() in WEAK_DB_PASSWORDS:
                raise SettingsError("PAINTLAB_DATABASE_URL uses a well-known password; set a strong one in production")
        elif not self.secret_key.get_secret_value():
            # Development: a random key per process (sessions do not survive a restart), never a fixed one.
            object.__setattr__(self, "secret_key", SecretStr(secrets.token_urlsafe(48)))
        return self

    @property
    def blob_path(self) -> Path:
        assert self.blob_dir is not None  # filled by the validator
        return self.blob_dir

    @property
    def is_sqlite(self) -> bool:
        return make_url(self.database_url).get_backend_name() == "sqlite"


def get_settings(**overrides: object) -> Settings:
    """The process's settings: environment variables, then ``overrides`` (keyword arguments win)."""
    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as error:  # one line per problem, naming the variable; no pydantic boilerplate
        problems = []
        for item in error.errors():
            name = "PAINTLAB_" + "_".join(str(part) for part in item["loc"]).upper() if item["loc"] else ""
            message = item["msg"].removeprefix("Value error, ")
            problems.append(f"{name}: {message}" if name and name not in message else message)
        raise SettingsError("invalid configuration: " + "; ".join(problems)) from None
