"""Rig daemon speed: sequencing overhead per flash event, and the full 604-event plan.

    .venv/bin/python bench/rig.py [--out bench/results]

1. Overhead per flash event (time the engine spends per step that is not waiting on the
   controller or the cameras: checks, hashing, bookkeeping) over Modbus TCP on loopback
   and over Modbus RTU on a socat pty pair, hardware timing zero, 151 cameras.
2. The full measurement plan, 151 lights x 4 loops = 604 events x 151 cameras, against
   the simulated dome in its own process (``paintlab rig sim``) with hardware timing
   zero at a reduced frame size; wall time, and the engine's peak memory while frames
   stream to disk.
3. What the real dome would take per material, from the simulator's timing model
   (recharge by flash quantity, exposure, readout), and the overhead as a fraction of it.
4. ``reply-time``: the simulated controller's reply time while its cameras render, with
   both cores busy. ``paintlab rig sim`` (the demo's 160x120 frames and timing scale 0.25)
   runs a capture of ``--reply-steps`` steps driven by an engine in this process, while an
   independent client in a process of its own polls the input registers and times every
   reply, and two CPU burners (``python -c 'while True: pass'``) occupy the cores. At 40 and
   151 cameras, rendering in the RenderPool (the default, 2 niced processes) against the
   baseline of rendering in a thread of the controller's process (``--render-workers 0``), and
   the control: the same burners and poller for 30 s with no capture (what the machine's load
   alone costs a reply); the ratio of the two p99s says how much the rendering adds.
5. ``timing``: the timing table of docs/rig-protocol.md 9.2 measured, not computed: a
   151-camera ``paintlab rig sim`` at timing scale 1 (``--frame``, default 16x12) captures
   ``--timing-lights`` lights in each of the 4 loops, driven by an engine in this process,
   while the independent poller times every reply. Per loop, the mean flash-to-flash
   interval (from the times the controller accepted each FIRE) against the overlapped model's
   (the previous flash's recharge + exposure + flash), FIRE to COMPLETED against exposure +
   flash + readout, the whole run against the model's
   total, and the slowest reply against the daemon's 0.5 s timeout.

Targets (issue 3): overhead median under 5 ms on both transports; the 604-event plan
under 60 s. Issue 10: reply time p99 under 20 ms at 40 and 151 cameras with both cores busy.

    .venv/bin/python bench/rig.py --only reply-time
    .venv/bin/python bench/rig.py --only timing
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import multiprocessing
import os
import re
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from paintlab.net import free_port
from rig_driver import plan as plans
from rig_driver.cameras import SpoolCameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient
from rig_driver.engine import Engine, EngineOptions
from rig_driver.modbus import ModbusLink
from rig_driver.registers import INPUT_COUNT, Command
from rig_driver.sim.cameras import VirtualCameraArray
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.server import rtu_server, tcp_server

CAMERAS = 151
OPTIONS = EngineOptions(frame_timeout_s=30, command_timeout_s=30)


def pty_pair():
    proc = subprocess.Popen(["socat", "-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"], stderr=subprocess.PIPE,
                            text=True)
    ptys = []
    while len(ptys) < 2:
        match = re.search(r"PTY is (\S+)", proc.stderr.readline())
        if match:
            ptys.append(match.group(1))
    return proc, ptys


async def overhead(transport: str, workdir: Path, lights: int) -> dict:
    """Median engine overhead per flash event on one transport, simulator in this process."""
    spool = workdir / f"spool-{transport}"
    virtual = VirtualCameraArray(cameras=CAMERAS, frame_size=(16, 12), spool=spool, texture_resolution=64)
    controller = SimulatedController(light_count=CAMERAS, timing=TimingModel(scale=0),
                                     on_trigger=virtual.on_trigger, on_abort=virtual.discard)
    socat = None
    if transport == "tcp":
        port = free_port()
        server, url = tcp_server(controller, "127.0.0.1", port), f"tcp://127.0.0.1:{port}"
    else:
        socat, (a, b) = pty_pair()
        server, url = rtu_server(controller, a, 115200), f"rtu://{b}?baudrate=115200"
    task = asyncio.create_task(server.serve_forever())
    await asyncio.sleep(0.2)
    client = ControllerClient(ModbusLink.from_url(url, timeout_s=1.0))
    plan = plans.measurement(range(lights), loops=plans.EXPOSURE_LOOPS[:1])
    engine = Engine(client, SpoolCameraArray(spool, virtual.camera_ids), CaptureStore(workdir / f"cap-{transport}"),
                    plan, options=OPTIONS)
    requests_before = controller.requests
    report = await engine.run()
    requests = (controller.requests - requests_before) / max(len(plan.steps), 1)
    client.close()
    await server.shutdown()
    task.cancel()
    if socat:
        socat.terminate()
    assert report.status == "complete", report.message
    return {"transport": transport, "events": len(plan.steps), "overhead_ms_median": 1e3 * float(
        np.median(report.overhead_s)), "overhead_ms_p95": 1e3 * float(np.percentile(report.overhead_s, 95)),
            "modbus_requests_per_event": requests, "seconds": report.seconds}


async def full_plan(workdir: Path, frame: str) -> dict:
    """The 604-event plan against ``paintlab rig sim`` in its own process."""
    port = free_port()
    spool = workdir / "spool-full"
    sim = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "rig", "sim", "--tcp", f"127.0.0.1:{port}",
                            "--spool", str(spool), "--cameras", str(CAMERAS), "--frame", frame,
                            "--timing-scale", "0"], stdout=subprocess.PIPE, text=True)
    sim.stdout.readline()
    try:
        client = ControllerClient(ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=1.0))
        plan = plans.measurement(range(CAMERAS))
        capture = workdir / "cap-full"
        engine = Engine(client, SpoolCameraArray(spool, tuple(f"c{n:03d}" for n in range(CAMERAS))),
                        CaptureStore(capture), plan, options=OPTIONS)
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.perf_counter()
        report = await engine.run()
        seconds = time.perf_counter() - start
        client.close()
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=30)
    size = sum(p.stat().st_size for p in (capture / "frames").iterdir())
    return {"events": len(plan.steps), "frames": len(plan.steps) * CAMERAS, "frame_size": frame,
            "status": report.status, "seconds": seconds, "events_per_second": len(plan.steps) / seconds,
            "overhead_ms_median": 1e3 * float(np.median(report.overhead_s)),
            "engine_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "engine_rss_before_mb": rss_before / 1024, "capture_mb": size / 2**20}


def _poll(url: str, seconds_path: str, stop_path: str) -> None:
    """The independent client: read the input registers back to back until ``stop_path`` exists; each
    reply's time (or the timeout, for none) goes to ``seconds_path`` as one float per line."""
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

    async def poll():
        link = ModbusLink.from_url(url, timeout_s=2.0)
        times = []
        while not os.path.exists(stop_path):
            t = time.perf_counter()
            try:
                await link.read_input(0, INPUT_COUNT)
            except Exception:  # no reply or a bad one: counted at what it cost
                pass
            times.append(time.perf_counter() - t)
            await asyncio.sleep(0.005)
        link.close()
        Path(seconds_path).write_text("\n".join(f"{x:.6f}" for x in times))

    asyncio.run(poll())


@contextlib.contextmanager
def polled_replies(url: str, workdir: Path, tag: str):
    """:func:`_poll` in a process of its own for the block's duration; the list it yields holds every
    reply's time in milliseconds once the block has ended."""
    seconds_path, stop_path = workdir / f"reply-{tag}.txt", workdir / f"stop-{tag}"
    poller = multiprocessing.get_context("spawn").Process(target=_poll, args=(url, str(seconds_path),
                                                                              str(stop_path)))
    poller.start()
    times_ms: list[float] = []
    try:
        yield times_ms
    finally:
        stop_path.write_text("")
        poller.join(timeout=60)
        if poller.is_alive():
            poller.kill()
    times_ms.extend(1e3 * float(x) for x in seconds_path.read_text().split())


def reply_time(workdir: Path, cameras: int, render_workers: int, steps: int, nice: int = 2,
               idle_seconds: float = 0.0) -> dict:
    """The controller's reply times during a capture of ``steps`` steps, both cores busy. With
    ``idle_seconds`` the control: no capture, the same burners and poller for that long (the
    reply time the machine's load alone gives)."""
    port = free_port()
    url = f"tcp://127.0.0.1:{port}"
    tag = f"{cameras}-{render_workers}-{'idle' if idle_seconds else 'capture'}"
    spool = workdir / f"spool-reply-{tag}"
    sim = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "rig", "sim", "--tcp", f"127.0.0.1:{port}",
                            "--spool", str(spool), "--cameras", str(cameras), "--frame", "160x120",
                            "--timing-scale", "0.25", "--render-workers", str(render_workers),
                            "--render-nice", str(nice)],
                           stdout=subprocess.PIPE, text=True)
    sim.stdout.readline()  # serving
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        lights = list(range(0, cameras, max(1, cameras // steps)))[:steps]
        plan = plans.measurement(lights, loops=plans.EXPOSURE_LOOPS[:1])

        async def capture():
            client = ControllerClient(ModbusLink.from_url(url, timeout_s=0.5))
            engine = Engine(client, SpoolCameraArray(spool, tuple(f"c{n:03d}" for n in range(cameras))),
                            CaptureStore(workdir / f"cap-reply-{tag}"), plan, options=OPTIONS)
            try:
                return await engine.run()
            finally:
                client.close()

        with polled_replies(url, workdir, tag) as replies:
            if idle_seconds:
                time.sleep(idle_seconds)
                report = None
            else:
                report = asyncio.run(capture())
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=60)
    times = np.array(replies)
    render = f"{render_workers} processes (nice {nice})" if render_workers else "a thread of the controller's process"
    return {"cameras": cameras, "frame_size": "160x120", "render": "idle (no capture)" if idle_seconds else render,
            "burners": 2, "steps": 0 if idle_seconds else len(plan.steps),
            "status": "idle" if idle_seconds else report.status,
            "capture_seconds": idle_seconds if idle_seconds else report.seconds, "replies": len(times),
            "reply_ms_p50": float(np.percentile(times, 50)), "reply_ms_p99": float(np.percentile(times, 99)),
            "reply_ms_max": float(times.max()), "replies_over_500ms": int((times > 500).sum())}


def overlapped_model(timing: TimingModel, steps) -> tuple[list[float], float]:
    """docs/rig-protocol.md 9.2's overlapped model: each flash waits for the previous flash's recharge (the
    first for nothing: the controller is charged at power-up), then exposure and flash; the last readout
    ends the run. Returns each step's flash-to-flash seconds after the first, and the run's total."""
    intervals, total, previous = [], 0.0, None
    for step in steps:
        charge = 0.0 if previous is None else timing.charge_s[int(previous.flash_quantity)]
        seconds = charge + step.exposure_us / 1e6 + timing.flash_s
        if previous is not None:
            intervals.append(seconds)
        total += seconds
        previous = step
    return intervals, total + timing.readout_s


def measured_timing(workdir: Path, frame: str, lights_per_loop: int) -> dict:
    """A 151-camera capture at timing scale 1 against the overlapped model, with the poller timing replies."""
    port = free_port()
    url = f"tcp://127.0.0.1:{port}"
    spool = workdir / "spool-timing"
    sim = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "rig", "sim", "--tcp", f"127.0.0.1:{port}",
                            "--spool", str(spool), "--cameras", str(CAMERAS), "--frame", frame,
                            "--timing-scale", "1"], stdout=subprocess.PIPE, text=True)
    sim.stdout.readline()  # serving
    lights = list(range(0, CAMERAS, CAMERAS // lights_per_loop))[:lights_per_loop]
    plan = plans.measurement(lights)
    fired: list[float] = []  # when each FIRE was accepted: the flash (the controller fires only when charged)
    completed: list[float] = []  # when the host saw that trigger's COMPLETED (frames in the spool, readout over)

    async def capture():
        client = ControllerClient(ModbusLink.from_url(url, timeout_s=0.5))
        command = client.command

        async def timed_command(which: Command, **fields) -> int:
            sequence = await command(which, **fields)
            if which == Command.FIRE:
                fired.append(time.perf_counter())
            return sequence

        fire = client.fire

        async def timed_fire(**fields) -> int:
            sequence = await fire(**fields)
            completed.append(time.perf_counter())
            return sequence

        client.command = timed_command
        client.fire = timed_fire
        engine = Engine(client, SpoolCameraArray(spool, tuple(f"c{n:03d}" for n in range(CAMERAS))),
                        CaptureStore(workdir / "cap-timing"), plan, options=OPTIONS)
        try:
            return await engine.run()
        finally:
            client.close()

    try:
        with polled_replies(url, workdir, "timing") as replies:
            report = asyncio.run(capture())
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=60)
    assert report.status == "complete" and len(fired) == len(plan.steps), report.message
    timing = TimingModel()
    model_intervals, model_total = overlapped_model(timing, plan.steps)
    loops = []
    for loop, (fq, iso) in enumerate(plans.EXPOSURE_LOOPS):
        indices = [s.index for s in plan.steps if s.loop == loop]
        # A loop's first step also waits for the previous loop's recharge: the mean over the loop's span.
        measured = (fired[indices[-1]] - fired[indices[0]]) / (len(indices) - 1)
        model = float(np.mean([model_intervals[i - 1] for i in indices[1:]]))
        fire_to_complete = float(np.median([completed[i] - fired[i] for i in indices]))
        model_complete = float(np.median([(s.exposure_us / 1e6 + timing.flash_s + timing.readout_s)
                                          for s in plan.steps if s.loop == loop]))
        loops.append({"loop": loop, "flash_quantity": int(fq), "iso": iso, "steps": len(indices),
                      "measured_interval_s": measured, "model_interval_s": model, "ratio": measured / model,
                      "fire_to_complete_s_median": fire_to_complete, "model_fire_to_complete_s": model_complete})
    times = np.array(replies)
    return {"cameras": CAMERAS, "frame_size": frame, "timing_scale": 1, "lights_per_loop": lights_per_loop,
            "steps": len(plan.steps), "run_seconds": report.seconds, "model_seconds": model_total,
            "run_over_model": report.seconds / model_total, "loops": loops, "replies": len(times),
            "reply_ms_p99": float(np.percentile(times, 99)), "reply_ms_max": float(times.max()),
            "replies_over_500ms": int((times > 500).sum()), "retries": report.retries}


def real_dome_time() -> dict:
    timing = TimingModel()
    plan = plans.measurement(range(CAMERAS))
    per_loop = {}
    for loop, (fq, iso) in enumerate(plans.EXPOSURE_LOOPS):
        per_loop[f"loop{loop} FQ{int(fq)} ISO{iso}"] = timing.event_seconds(int(fq), 5000)
    total = sum(timing.event_seconds(int(s.flash_quantity), s.exposure_us) for s in plan.steps)
    return {"event_seconds_by_loop": per_loop, "measurement_seconds": total, "measurement_minutes": total / 60}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--lights", type=int, default=60, help="events for the overhead runs")
    parser.add_argument("--frame", default="16x12", help="sensor size for the full plan")
    parser.add_argument("--reply-steps", type=int, default=10,
                        help="capture steps per reply-time run at 40 cameras (half that at 151)")
    parser.add_argument("--render-nice", type=int, default=2, help="the render processes' niceness (reply-time)")
    parser.add_argument("--cameras", type=int, nargs="+", default=[40, 151], help="camera counts (reply-time)")
    parser.add_argument("--timing-lights", type=int, default=6, help="lights per loop (timing)")
    parser.add_argument("--only", choices=["reply-time", "timing"], help="run only this section (merged into rig.json)")
    args = parser.parse_args()
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # its errors are ours, as LinkErrors
    workdir = Path(tempfile.mkdtemp(prefix="paintlab-rig-bench-"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.only == "timing":
        results = json.loads((out / "rig.json").read_text()) if (out / "rig.json").exists() else {}
        r = results["timing"] = measured_timing(workdir, args.frame, args.timing_lights)
        print(f"timing at {r['cameras']} cameras, scale 1: {r['steps']} steps in {r['run_seconds']:.2f} s, the "
              f"overlapped model {r['model_seconds']:.2f} s (measured / model = {r['run_over_model']:.3f})")
        for loop in r["loops"]:
            print(f"  loop {loop['loop']} (FQ{loop['flash_quantity']}, ISO {loop['iso']}): flash to flash "
                  f"{loop['measured_interval_s']:.3f} s, model {loop['model_interval_s']:.3f} s "
                  f"(ratio {loop['ratio']:.3f}); FIRE to COMPLETED {loop['fire_to_complete_s_median']:.3f} s, "
                  f"model {loop['model_fire_to_complete_s']:.3f} s")
        print(f"  replies: {r['replies']}, p99 {r['reply_ms_p99']:.1f} ms, max {r['reply_ms_max']:.1f} ms, "
              f"{r['replies_over_500ms']} over the 500 ms timeout; {r['retries']} retries")
        (out / "rig.json").write_text(json.dumps(results, indent=1))
        print(f"wrote {out / 'rig.json'}")
        return 0
    if args.only == "reply-time":
        results = json.loads((out / "rig.json").read_text()) if (out / "rig.json").exists() else {}
        results["reply_time"] = []
        for cameras in args.cameras:
            rows = []
            for workers, idle in ((2, 0.0), (0, 0.0), (2, 30.0)):
                r = reply_time(workdir, cameras, workers, args.reply_steps if cameras <= 40 else args.reply_steps // 2,
                               args.render_nice, idle_seconds=idle)
                results["reply_time"].append(r)
                rows.append(r)
                print(f"reply time, {cameras} cameras rendering in {r['render']}, 2 burners: p50 "
                      f"{r['reply_ms_p50']:.1f} ms, p99 {r['reply_ms_p99']:.1f} ms, max {r['reply_ms_max']:.1f} ms "
                      f"({r['replies']} replies, {r['replies_over_500ms']} over 500 ms; capture {r['status']} in "
                      f"{r['capture_seconds']:.1f} s)", flush=True)
            print(f"  {cameras} cameras: p99 while rendering in processes / p99 of the idle controller under the "
                  f"same load = {rows[0]['reply_ms_p99'] / rows[2]['reply_ms_p99']:.2f}", flush=True)
        (out / "rig.json").write_text(json.dumps(results, indent=1))
        print(f"wrote {out / 'rig.json'}")
        return 0
    results = {"machine": {"cpus": os.cpu_count()}, "cameras": CAMERAS}
    results["overhead"] = [asyncio.run(overhead(t, workdir, args.lights)) for t in ("tcp", "rtu")]
    for r in results["overhead"]:
        print(f"{r['transport']}: overhead per flash event median {r['overhead_ms_median']:.2f} ms "
              f"(p95 {r['overhead_ms_p95']:.2f} ms), {r['modbus_requests_per_event']:.1f} Modbus requests per event",
              flush=True)
    results["full_plan"] = asyncio.run(full_plan(workdir, args.frame))
    f = results["full_plan"]
    print(f"full plan: {f['events']} events, {f['frames']} frames at {f['frame_size']} in {f['seconds']:.1f} s "
          f"({f['events_per_second']:.1f} events/s), engine peak RSS {f['engine_peak_rss_mb']:.0f} MB, "
          f"capture {f['capture_mb']:.0f} MB, status {f['status']}", flush=True)
    results["real_dome"] = real_dome_time()
    d = results["real_dome"]
    worst = max(r["overhead_ms_median"] for r in results["overhead"]) / 1e3
    results["overhead_fraction_of_real_event"] = worst / (d["measurement_seconds"] / f["events"])
    print(f"real dome (timing model): {d['measurement_minutes']:.1f} min per material; sequencing overhead is "
          f"{100 * results['overhead_fraction_of_real_event']:.2f}% of a real flash event")
    (out / "rig.json").write_text(json.dumps(results, indent=1))
    print(f"wrote {out / 'rig.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
