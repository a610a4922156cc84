"""Bodies of the admin routes: users and their API keys."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field

from server.materials.schemas import Text
from server.pages import Page
from store.enums import Role
from store.models import ApiKey, User


class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"name": "alice", "role": "technician",
                                                                               "password": "correct horse battery"}]})

    name: Text = Field(min_length=1, max_length=100)
    role: Role
    password: str | None = Field(default=None, min_length=8, max_length=1024,
                                 description="for the browser login; without it the user has API keys only")


class UserUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    role: Role | None = None
    disabled: bool | None = Field(default=None, description="a disabled user's keys and sessions stop working")


class UserPublic(BaseModel):
    id: int
    name: str
    role: Role
    disabled: bool
    has_password: bool
    created_at: dt.datetime

    @classmethod
    def from_row(cls, row: User) -> UserPublic:
        return cls(id=row.id, name=row.name, role=row.role, disabled=row.disabled,
                   has_password=row.password_hash is not None, created_at=row.created_at)


class UserPage(Page[UserPublic]):
    """The users, by name."""


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"label": "lab PC",
                                                                               "expires_days": 90}]})

    label: Text = Field(min_length=1, max_length=100, description="what the key is for")
    scopes: list[str] | None = Field(default=None, max_length=10, description="default: all of the owner's role")
    expires_days: float | None = Field(default=None, gt=0, le=3650, description="default: never")


class KeyPublic(BaseModel):
    prefix: str = Field(description="the key's public part, pl_<prefix>_...; revoke by it")
    owner: str
    label: str
    scopes: list[str]
    created_at: dt.datetime
    expires_at: dt.datetime | None
    revoked_at: dt.datetime | None

    @classmethod
    def from_row(cls, row: ApiKey) -> KeyPublic:
        return cls(prefix=row.prefix, owner=row.owner.name, label=row.name, scopes=list(row.scopes),
                   created_at=row.created_at, expires_at=row.expires_at, revoked_at=row.revoked_at)


class KeyCreated(KeyPublic):
    key: str = Field(description="the whole key: shown only in this answer, never stored")


class KeyPage(Page[KeyPublic]):
    """API keys, newest first."""
