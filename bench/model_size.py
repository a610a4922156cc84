"""Storing a big fitted model: the body's validation on the event loop, old against new, and a live server.

    .venv/bin/python bench/model_size.py [--sizes-mb 1 5]

Prints, per size: the time to validate the body as the server did before issue 16
(pydantic's JsonValue plus a Python walk of every value) and as it does now (one pass of
the C JSON encoder, the walk only for a document that fails), their ratio, and on a live
uvicorn server (SQLite) the time to store the model with the longest /health answer
meanwhile (the event loop is free while it stores).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import random
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated

import httpx
from pydantic import AfterValidator, BaseModel, JsonValue

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "server"))
import live_server as live_servers  # noqa: E402

from server import auth  # noqa: E402
from server.app import create_app  # noqa: E402
from server.materials.schemas import FittedModelCreate  # noqa: E402
from store import db  # noqa: E402
from store import settings as store_settings  # noqa: E402


def _old_walk(value, where=""):
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(where)
    if isinstance(value, str) and "\x00" in value:
        raise ValueError(where)
    if isinstance(value, dict):
        for key, item in value.items():
            _old_walk(item, f"{where}.{key}" if where else str(key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            _old_walk(item, f"{where}.{index}" if where else str(index))
    return value


class OldBody(BaseModel):
    """The fitted model's body as validated before: JsonValue and a Python walk."""

    parameters: Annotated[dict[str, JsonValue], AfterValidator(_old_walk)]
    diagnostics: Annotated[dict[str, JsonValue], AfterValidator(_old_walk)]
    pipeline_version: str
    provenance: dict[str, JsonValue]


def body_of(megabytes: float) -> dict:
    rng = random.Random(1)
    values = [round(rng.random(), 6) for _ in range(int(megabytes * 2**20 / 10))]
    return {"parameters": {"kd": [0.05] * 3, "lobes": [{"ks": 0.4, "m": 0.3, "F0": 0.9}], "table": values},
            "diagnostics": {"relative_rms": 0.03}, "pipeline_version": "0.1.0",
            "provenance": {"inputs": [], "options": {}}}


def best_of(n: int, call) -> float:
    times = []
    for _ in range(n):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return min(times)


def live(raw_bodies: dict[float, bytes]) -> dict[float, tuple[float, float]]:
    tmp = tempfile.mkdtemp()
    url = f"sqlite:///{tmp}/paintlab.db"
    db.upgrade(url)
    engine = db.make_engine(url)
    with db.session_scope(engine) as session:
        key = auth.create_api_key(session, owner=auth.get_or_create_user(session, name="bench", role="admin"),
                                  name="bench")[1]
    server = live_servers.start(create_app(store_settings.Settings(data_dir=tmp, database_url=url), engine=engine))
    headers = {"Authorization": f"Bearer {key}"}
    results = {}

    async def one(raw: bytes) -> tuple[float, float]:
        async with httpx.AsyncClient(base_url=server.url, timeout=300, headers=headers) as client:
            material = (await client.post("/api/v1/materials", json={"name": "big"})).json()
            health: list[float] = []

            async def poll():
                while True:
                    start = time.perf_counter()
                    await client.get("/api/v1/health")
                    health.append(time.perf_counter() - start)
                    await asyncio.sleep(0.05)

            poller = asyncio.create_task(poll())
            await asyncio.sleep(0.3)
            start = time.perf_counter()
            response = await client.post(f"/api/v1/materials/{material['id']}/models", content=raw,
                                         headers={"Content-Type": "application/json"})
            took = time.perf_counter() - start
            poller.cancel()
            assert response.status_code == 201, response.text
            return took, max(health)

    try:
        for size, raw in raw_bodies.items():
            results[size] = asyncio.run(one(raw))
    finally:
        server.stop()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes-mb", type=float, nargs="+", default=[1.0, 5.0])
    args = parser.parse_args()
    raws = {}
    print(f"{'size':>8} {'old validation':>15} {'new':>8} {'ratio':>6}")
    for size in args.sizes_mb:
        body = body_of(size)
        raw = json.dumps(body).encode()
        raws[size] = raw
        old = best_of(3, lambda body=body: OldBody.model_validate(body))
        new = best_of(3, lambda body=body: FittedModelCreate.model_validate(body))
        print(f"{len(raw) / 2**20:6.1f}MB {old:14.3f}s {new:7.3f}s {old / new:5.1f}x", flush=True)
    print(f"{'size':>8} {'store (live)':>13} {'/health max meanwhile':>22}")
    for size, (took, health) in live(raws).items():
        print(f"{len(raws[size]) / 2**20:6.1f}MB {took:12.2f}s {health:21.2f}s", flush=True)


if __name__ == "__main__":
    main()
