"""Many requests at once on a real uvicorn server: every one is answered, none waits for the pool's timeout.

Without the concurrency limit (server/limits.py), 100 simultaneous requests put all 40 of
FastAPI's threads to waiting for a database connection while every connection belongs to
a request waiting for a thread; nothing moves until SQLAlchemy's 30 s pool timeout.
"""

from __future__ import annotations

import asyncio
import time

import httpx
import live_server as live_servers
import pytest

from server.app import create_app
from server.limits import MAX_CONCURRENT_REQUESTS
from store.db import POOL_OVERFLOW, POOL_SIZE


@pytest.fixture
def live_url(api, settings, engine):
    server = live_servers.start(create_app(settings, engine=engine))
    yield server.url
    server.stop()


def test_the_limit_is_below_the_pool():
    assert MAX_CONCURRENT_REQUESTS < POOL_SIZE + POOL_OVERFLOW


def test_a_burst_of_requests_is_answered_without_waiting_for_the_pool(api, live_url, sample_materials, fit_body):
    created = api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=api.as_admin()).json()
    api.client.post(f"/api/v1/materials/{created['id']}/models", json=fit_body(), headers=api.as_admin())
    headers = api.headers("viewer")

    async def burst() -> list[int]:
        limits = httpx.Limits(max_connections=150, max_keepalive_connections=150)
        async with httpx.AsyncClient(base_url=live_url, headers=headers, limits=limits, timeout=60) as client:
            requests = [client.get(f"/api/v1/materials/{created['id']}") if n % 2 else
                        client.get("/api/v1/materials", params={"q": "silver"}) for n in range(150)]
            return [r.status_code for r in await asyncio.gather(*requests)]

    start = time.monotonic()
    statuses = asyncio.run(burst())
    took = time.monotonic() - start
    assert statuses == [200] * 150
    assert took < 20, f"150 requests took {took:.1f} s: something waited for the pool's 30 s timeout"
