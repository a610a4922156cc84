"""REST latency under load with live-event clients connected, and the demo measurement's time by stage.

    .venv/bin/python bench/api.py [--rates 50,100,200] [--seconds 20] [--sse 50] [--materials 300]
    .venv/bin/python bench/api.py --database-url postgresql+psycopg://postgres@127.0.0.1:5432/test
    .venv/bin/python bench/api.py --configs 1:0,2:5  # server set-ups: processes:key-cache-seconds
    .venv/bin/python bench/api.py --demo          # then also run `paintlab demo` once and time its stages
    .venv/bin/python bench/api.py --demo-only     # only that

1. A server (``paintlab serve`` in its own process, its own data directory) holding
   ``--materials`` materials, each with a fitted model as the pipeline writes its parameters
   (a real fit of the virtual silver paint). An open-loop load issues requests on a fixed
   schedule at each of ``--rates`` per second, alternating a material GET and a search; each
   latency is measured from the request's scheduled time, so a server that falls behind
   shows it (no coordinated omission). Two runs in this process: the baseline with no
   event stream, then with ``--sse`` clients connected to ``/api/v1/events`` while events
   are published at 5 per second (a running measurement: a rig step a second and two
   workers reporting progress twice a second each), so the streams carry traffic. Target (issue 5): p95
   under 200 ms with the 50 streams. Each of ``--configs`` (server processes, API-key cache
   seconds) is measured in turn on the same data; the first, one process reading every
   request's key from the database (the server before the cache), is the baseline the others'
   p95 is divided into. The load generator and its 50 streams share the machine's cores.
2. ``--demo``: ``paintlab demo`` on a free port and a fresh data directory, until its
   measurement is complete; the time of each stage from the measurement's and the jobs'
   timestamps (calibration, capture, each pipeline stage).

Results go to bench/results/api.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from paintlab.net import free_port

ROOT = Path(__file__).resolve().parents[1]
EVENT_RATE = 5.0  # events per second while the SSE clients are connected


def paintlab(*args: str, env: dict, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "paintlab", *args], env=env, check=True, capture_output=True,
                          text=True, **kwargs)


def fitted_model_body() -> dict:
    """A real fitted model: the virtual silver paint, synthesised and fitted as the pipeline does. Its
    diagnostics hold the residuals only; the pipeline's also hold the plot samples, so a real
    material GET carries more bytes than the bench's (printed, and kept as ``material_get_bytes``)."""
    from carpaint import extract, synth
    from carpaint.fit import FitOptions, fit_samples
    from carpaint.virtual_paint import preset
    from workers.pipeline import finite_json

    with tempfile.TemporaryDirectory() as tmp:
        from carpaint import bundle

        b = bundle.open_bundle(synth.synthesize(preset("silver-metallic"), Path(tmp) / "b", geometry=synth.dome(40),
                                                resolution=(16, 16), seed=1))
        result = fit_samples(extract.extract(b), FitOptions())
    document = finite_json(result.to_json())
    return {"parameters": document, "diagnostics": {"residuals": document["residuals"]}, "pipeline_version": "bench"}


def start_server(env: dict, port: int, log: Path, *, processes: int = 1) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-m", "paintlab", "serve", "--port", str(port), "--processes",
                                str(processes)], env=env, stdout=open(log, "a"), stderr=subprocess.STDOUT)  # noqa: SIM115
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1).status_code == 200:
                return process
        except httpx.HTTPError:
            time.sleep(0.2)
    process.kill()
    raise SystemExit(f"the server did not start; see {log}")


def stop_server(server: subprocess.Popen, log: Path) -> None:
    server.send_signal(signal.SIGINT)
    try:
        server.wait(40)
    except subprocess.TimeoutExpired:
        server.kill()
        print("the server did not stop within 40 s of Ctrl-C; its log:\n" + log.read_text())


async def sse_client(base: str, key: str, stop: asyncio.Event, counts: list[int]) -> None:
    async with httpx.AsyncClient(base_url=base, headers={"X-API-Key": key}, timeout=None) as client:
        async with client.stream("GET", "/api/v1/events", params={"channels": "jobs"}) as response:
            response.raise_for_status()
            async for line in response.aiter_lines():
                if line.startswith("data:"):
                    counts[0] += 1
                if stop.is_set():
                    return


async def publisher(engine_url: str, stop: asyncio.Event, rate: float) -> None:
    from store.db import make_engine, session_scope
    from store.events import publish

    engine = make_engine(engine_url)
    n = 0
    while not stop.is_set():
        with session_scope(engine) as session:
            publish(session, "jobs", "job", {"job": n, "state": "running", "progress": (n % 100) / 100})
        n += 1
        await asyncio.sleep(1 / rate)
    engine.dispose()


class Connection:
    """One keep-alive HTTP/1.1 connection: a request written as bytes, the response read by its
    Content-Length. Much cheaper per request than a general client, so that on this 2-core
    machine the load generator takes as little as possible from the server it measures."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, port: int) -> Connection:
        return cls(*await asyncio.open_connection("127.0.0.1", port))

    async def get(self, path: str, key: str) -> int:
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nX-API-Key: {key}\r\n\r\n".encode())
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = int(re.search(rb"(?i)content-length: *(\d+)", head).group(1))
        await self.reader.readexactly(length)
        return status

    def close(self) -> None:
        self.writer.close()


async def load(port: int, key: str, *, rate: float, seconds: float, material_ids: list[int]) -> dict:
    """Open-loop: request k is due at start + k / rate, and its latency counts from then."""
    latencies: dict[str, list[float]] = {"get": [], "search": []}
    errors = 0
    idle: list[Connection] = [await Connection.open(port) for _ in range(32)]
    rng = np.random.default_rng(0)
    start = time.perf_counter() + 0.5

    async def one(k: int) -> None:
        nonlocal errors
        due = start + k / rate
        await asyncio.sleep(max(0.0, due - time.perf_counter()))
        kind = "get" if k % 2 == 0 else "search"
        if kind == "get":
            path = f"/api/v1/materials/{material_ids[int(rng.integers(len(material_ids)))]}"
        else:
            path = f"/api/v1/materials?q=paint+{int(rng.integers(100))}&tag=bench&limit=20"
        connection = idle.pop() if idle else await Connection.open(port)
        try:
            status = await connection.get(path, key)
        except (asyncio.IncompleteReadError, ConnectionError):  # the server closed an idle keep-alive: reconnect
            connection.close()
            connection = await Connection.open(port)
            status = await connection.get(path, key)
        latencies[kind].append(time.perf_counter() - due)
        idle.append(connection)
        if status != 200:
            errors += 1

    await asyncio.gather(*(one(k) for k in range(int(rate * seconds))))
    for connection in idle:
        connection.close()
    out = {"errors": errors, "connections": len(idle)}
    for kind, values in latencies.items():
        v = np.array(values) * 1000
        out[kind] = {"n": len(v), "p50_ms": float(np.percentile(v, 50)), "p95_ms": float(np.percentile(v, 95)),
                     "p99_ms": float(np.percentile(v, 99))}
    return out


async def run_load(port: int, key: str, database_url: str, *, rate: float, seconds: float, sse: int,
                   material_ids: list[int]) -> dict:
    base = f"http://127.0.0.1:{port}"
    stop = asyncio.Event()
    counts = [0]
    clients = [asyncio.create_task(sse_client(base, key, stop, counts)) for _ in range(sse)]
    pub = asyncio.create_task(publisher(database_url, stop, EVENT_RATE)) if sse else None
    await asyncio.sleep(2.0 if sse else 0.0)  # let the streams connect
    result = await load(port, key, rate=rate, seconds=seconds, material_ids=material_ids)
    stop.set()
    for task in clients:
        task.cancel()
    if pub:
        await pub
    await asyncio.gather(*clients, return_exceptions=True)
    result["sse_clients"] = sse
    result["sse_events_received"] = counts[0]
    return result


def bench_latency(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        database_url = args.database_url or f"sqlite:///{data / 'paintlab.db'}"
        env = {**os.environ, "PAINTLAB_DATA_DIR": str(data), "PAINTLAB_DATABASE_URL": database_url}
        if args.database_url:
            from sqlalchemy import text

            from store.db import make_engine

            engine = make_engine(database_url)  # a clean schema: the bench owns this database
            with engine.begin() as c:
                c.execute(text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
            engine.dispose()
        paintlab("db", "upgrade", env=env)
        created = paintlab("apikey", "create", "--name", "bench", "--role", "admin", env=env)
        key = created.stdout.strip().splitlines()[-1]
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        log = data / "server.log"
        server = start_server(env, port, log)
        try:
            body = fitted_model_body()
            ids = []
            with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=30) as api:
                for n in range(args.materials):
                    m = api.post("/api/v1/materials", json={"name": f"paint {n}", "paint_code": f"B{n:04d}",
                                                            "tags": ["bench", f"group-{n % 10}"]}).json()
                    api.post(f"/api/v1/materials/{m['id']}/models", json=body).raise_for_status()
                    ids.append(m["id"])
                get_bytes = len(api.get(f"/api/v1/materials/{ids[0]}").content)
                print(f"{len(ids)} materials; a material GET answers {get_bytes} bytes", flush=True)
        finally:
            stop_server(server, log)
        runs = []
        for config in args.configs:  # the baseline first: one process, every request reads its key
            server = start_server({**env, "PAINTLAB_AUTH_CACHE_S": str(config["auth_cache_s"])}, port, log,
                                  processes=config["processes"])
            try:
                for rate in args.rates:
                    for sse in (0, args.sse):
                        run = asyncio.run(run_load(port, key, database_url, rate=rate, seconds=args.seconds, sse=sse,
                                                  material_ids=ids))
                        run.update(rate_per_s=rate, **config)
                        runs.append(run)
                        print(f"{config['processes']} process(es), key cache {config['auth_cache_s']:g} s: "
                              f"{rate:5.0f} requests/s, {sse:2d} SSE clients ({run['sse_events_received']} events "
                              f"received): GET p50 {run['get']['p50_ms']:.1f} p95 {run['get']['p95_ms']:.1f} ms; "
                              f"search p50 {run['search']['p50_ms']:.1f} p95 {run['search']['p95_ms']:.1f} ms; "
                              f"{run['errors']} errors", flush=True)
            finally:
                stop_server(server, log)
    return {"database": "postgresql" if args.database_url else "sqlite", "seconds": args.seconds,
            "materials": args.materials, "material_get_bytes": get_bytes, "cpu_count": os.cpu_count(), "runs": runs}


def bench_demo(args) -> dict:
    """``paintlab demo`` once; the stage times from the database it leaves."""
    from sqlalchemy import select

    from store.db import make_engine, session_scope
    from store.models import Job, Measurement

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "demo"
        port = free_port()
        started = time.monotonic()
        demo = subprocess.Popen([sys.executable, "-m", "paintlab", "demo", "--port", str(port), "--data-dir",
                                 str(data)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines, calibrated_s = [], None
        for line in demo.stdout:
            print("  demo |", line.rstrip())
            lines.append(line)
            if calibrated_s is None and re.search(r"calibration: \d+ cameras placed", line):
                calibrated_s = time.monotonic() - started
            if re.search(r"measurement \d+: done in", line) or "demo:" in line and "stopped" in line:
                break
        total_s = time.monotonic() - started
        demo.send_signal(signal.SIGINT)
        demo.wait(60)
        engine = make_engine(f"sqlite:///{data / 'paintlab.db'}")
        with session_scope(engine) as session:
            m = session.scalars(select(Measurement)).one()
            stages: dict[str, float] = {}
            spans: dict[str, list] = {}
            for job in session.scalars(select(Job).order_by(Job.id)):
                if job.started_at and job.finished_at:
                    stages[job.kind] = stages.get(job.kind, 0.0) + (job.finished_at - job.started_at).total_seconds()
                    first, last = spans.get(job.kind, (job.started_at, job.finished_at))
                    spans[job.kind] = (min(first, job.started_at), max(last, job.finished_at))
            wall = {kind: (last - first).total_seconds() for kind, (first, last) in spans.items()}
            result = {"state": m.state, "total_s": total_s, "calibration_s": calibrated_s,
                      "capture_s": (m.captured_at - m.started_at).total_seconds() if m.captured_at else None,
                      "processing_s": (m.finished_at - m.captured_at).total_seconds() if m.finished_at else None,
                      "job_seconds_by_kind": stages, "wall_seconds_by_kind": wall}
        engine.dispose()
    return result


def parse_configs(text: str) -> list[dict]:
    configs = []
    for item in text.split(","):
        processes, _, cache = item.partition(":")
        configs.append({"processes": int(processes), "auth_cache_s": float(cache or 5)})
    return configs


def ratios(runs: list[dict]) -> None:
    """Each set-up's p95 against the baseline's (the first set-up), point by point."""
    def setup(run: dict) -> tuple:
        return run.get("processes", 1), run.get("auth_cache_s", 0.0)

    baseline = {(r["rate_per_s"], r["sse_clients"]): r for r in runs if setup(r) == setup(runs[0])}
    for run in runs:
        base = baseline.get((run["rate_per_s"], run["sse_clients"]))
        if base is None or base is run:
            continue
        print(f"{run['processes']} process(es), key cache {run['auth_cache_s']:g} s, {run['rate_per_s']:.0f}/s, "
              f"{run['sse_clients']} SSE: baseline p95 / this p95 = {base['get']['p95_ms'] / run['get']['p95_ms']:.1f} "
              f"(GET), {base['search']['p95_ms'] / run['search']['p95_ms']:.1f} (search)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rates", type=lambda t: [float(r) for r in t.split(",")], default=[50.0, 100.0, 200.0],
                        help="offered loads to run, requests per second (default 50,100,200)")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--sse", type=int, default=50)
    parser.add_argument("--configs", type=parse_configs, default=parse_configs("1:0,1:5,2:5"),
                        help="server set-ups, processes:key-cache-seconds, comma-separated; the first is the "
                             "baseline (default 1:0,1:5,2:5)")
    parser.add_argument("--materials", type=int, default=300)
    parser.add_argument("--database-url", help="a PostgreSQL URL (its public schema is dropped and recreated)")
    parser.add_argument("--demo", action="store_true", help="also time `paintlab demo` by stage")
    parser.add_argument("--demo-only", action="store_true", help="only the demo (keeps the latency results on file)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    args = parser.parse_args()
    out = args.out / ("api.json" if not args.database_url else "api-postgresql.json")
    results = json.loads(out.read_text()) if out.exists() else {}  # each run replaces only its own part
    if not args.demo_only:
        results["latency"] = bench_latency(args)
    runs = results.get("latency", {}).get("runs", [])
    ratios(runs)
    for run in runs:
        if run["sse_clients"] and run["rate_per_s"] == 200:
            verdict = "meets" if run["get"]["p95_ms"] < 200 and run["search"]["p95_ms"] < 200 else "misses"
            print(f"target (p95 < 200 ms at 200 requests/s with {run['sse_clients']} SSE clients), "
                  f"{run.get('processes', 1)} process(es), key cache {run.get('auth_cache_s', 0):g} s: {verdict}")
    if args.demo or args.demo_only:
        results["demo"] = bench_demo(args)
        d = results["demo"]
        print(f"demo: {d['state']} in {d['total_s']:.0f} s: calibration {d['calibration_s'] or 0:.0f} s, capture "
              f"{d['capture_s'] or 0:.0f} s, processing {d['processing_s'] or 0:.0f} s")
        for kind, seconds in d["job_seconds_by_kind"].items():
            print(f"  {kind:20s} {seconds:7.1f} s summed over its jobs, {d['wall_seconds_by_kind'][kind]:6.1f} s wall")
    args.out.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
