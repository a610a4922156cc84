"""What the store's services refuse; the API answers each with its status (server/errors.py), a job fails with it."""

from __future__ import annotations


class StoreError(Exception):
    """An expected refusal; the message says why (and, where it can, what to do)."""


class NotFound(StoreError):
    """No row has that id (404 from the API)."""


class Invalid(StoreError):
    """The input is not acceptable (422 ``validation_error``)."""


class Conflict(StoreError):
    """The change lost a race or clashes with the current state (409 ``conflict``)."""
