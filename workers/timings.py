"""Stage timings of one measurement through real workers (not a test; the figures in docs/workers.md).

    python -m workers.timings SESSION [--processes 2] [--resolution 16]

SESSION is a simulated session (``paintlab rig simulate-session``). A throw-away SQLite
database and data directory are made; the measurement runs through ``paintlab worker
--burst`` on the embedded backend; each stage's job time (summed) and wall span are printed.
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from store import db
from store.enums import MeasurementState
from store.models import Material, Measurement, Rig
from workers import pipeline


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", type=Path)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--resolution", type=int, default=16)
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="paintlab-timings-"))
    os.environ.update(PAINTLAB_DATA_DIR=str(tmp / "data"), PAINTLAB_DATABASE_URL=f"sqlite:///{tmp}/paintlab.db",
                      PAINTLAB_ENVIRONMENT="test", PAINTLAB_REDIS_URL="")
    db.upgrade(os.environ["PAINTLAB_DATABASE_URL"])
    sessions = db.session_factory(db.make_engine(os.environ["PAINTLAB_DATABASE_URL"]))
    with sessions() as session:
        material = Material(name="timings", tags=[])
        rig = Rig(name="timings", daemon_host="127.0.0.1", daemon_port=1, simulated=True)
        session.add_all([material, rig])
        session.flush()
        measurement = Measurement(material_id=material.id, rig_id=rig.id, capture_path=str(args.session.resolve()),
                                  plan={"resolution": [args.resolution, args.resolution]})
        session.add(measurement)
        session.commit()
        measurement_id = measurement.id
        pipeline.submit_measurement(session, measurement_id)
    began = time.monotonic()
    subprocess.run([str(Path(sys.executable).with_name("paintlab")), "worker", "--processes", str(args.processes),
                    "--burst"], check=True)
    wall = time.monotonic() - began
    with sessions() as session:
        jobs = pipeline.measurement_jobs(session, measurement_id)
        state = session.get(Measurement, measurement_id).state
        print(f"measurement {state}: {len(jobs)} jobs, wall {wall:.1f} s with {args.processes} processes")
        by_kind = collections.defaultdict(list)
        for job in jobs:
            by_kind[job.kind].append(job)
        for kind, group in by_kind.items():
            total = sum((j.finished_at - j.started_at).total_seconds() for j in group)
            span = (max(j.finished_at for j in group) - min(j.started_at for j in group)).total_seconds()
            print(f"{kind:22s} jobs {len(group):3d}  job time {total:6.1f} s  span {span:6.1f} s")
    return 0 if state == MeasurementState.completed else 1


if __name__ == "__main__":
    sys.exit(main())
