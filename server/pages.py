"""The one page shape every list route answers: ``{items, total, limit, offset}`` (docs/api.md, "Lists").

Each resource names its page as a subclass, ``class RigPage(Page[RigPublic])``, so that the OpenAPI schema
(and the dashboard's generated types, the Python client's classes) calls it ``RigPage`` rather than pydantic's
``Page_RigPublic_``.
"""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel, Field

Item = TypeVar("Item", bound=BaseModel)


class Page(BaseModel, Generic[Item]):
    items: list[Item] = Field(description="this page's items, in the list's order")
    total: int = Field(description="how many items the list has (after its filters), over all pages")
    limit: int = Field(description="at most this many items per page (the request's `limit`)")
    offset: int = Field(description="this many items were skipped (the request's `offset`)")
