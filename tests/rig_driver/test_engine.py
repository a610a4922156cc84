"""The engine on the simulated dome over real Modbus TCP: runs, control, faults, recovery."""

from __future__ import annotations

import asyncio
import dataclasses
import json

import numpy as np
import pytest
from simdome import running_dome

from rig_driver import plan as plans
from rig_driver.cameras import spool_entry
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerError
from rig_driver.engine import MAX_PENDING_WRITES, Engine, EngineOptions
from rig_driver.registers import FlashQuantity, Interlock, State
from rig_driver.sim.controller import FaultPlan

CAMERAS = 6
FAST = EngineOptions(frame_timeout_s=2.0, command_timeout_s=3.0, heartbeat_s=0.05, suspend_poll_s=0.01,
                     link_lost_timeout_s=2.0)


def fire_sequence(step_index: int) -> int:
    """Each step sends ARM then FIRE; sequence numbers start at 1."""
    return 2 * step_index + 2


def assert_capture_complete(root, plan):
    store = CaptureStore(root)
    steps = [r for r in store.records() if r["type"] == "step"]
    assert sorted(r["step"]["index"] for r in steps) == [s.index for s in plan.steps]  # each exactly once
    files = sorted(p.relative_to(root).as_posix() for p in (root / "frames").iterdir())
    assert files == sorted(r["file"] for r in steps)  # no stray file, none lost
    for r in steps:
        assert sorted(store.read_frames(r)) == [f"c{n:03d}" for n in range(CAMERAS)]  # checksum verified
        assert [f["camera"] for f in r["frames"]] == [f"c{n:03d}" for n in range(CAMERAS)]
        assert all(f["light"] == r["step"]["light"] for f in r["frames"])  # labelled by the trigger itself
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["steps_completed"] == len(plan.steps)
    return store, steps


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, timeout=60))


def test_a_measurement_runs_to_completion_and_leaves_the_rig_safe(tmp_path):
    plan = plans.measurement(range(CAMERAS))

    async def scenario():
        async with running_dome(tmp_path) as dome:
            events = []
            engine = Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan, options=FAST,
                            emit=events.append)
            report = await engine.run()
            return report, events, dome.controller

    report, events, controller = run(scenario())
    assert report.status == "complete" and report.retries == 0
    store, steps = assert_capture_complete(tmp_path / "cap", plan)
    assert controller.state == State.IDLE and not controller.led_board
    assert controller.flash_count == len(plan.steps)
    progress = [e for e in events if e["event"] == "progress"]
    assert [e["done"] for e in progress] == list(range(1, len(plan.steps) + 1))
    # The four loops really differ in exposure: FQ2 frames are brighter than FQ0 ones.
    fq2 = store.read_frames(steps[0])["c000"].astype(float).mean()
    fq0 = store.read_frames(steps[2 * CAMERAS])["c000"].astype(float).mean()
    assert steps[2 * CAMERAS]["step"]["flash_quantity"] == int(FlashQuantity.FQ0)
    assert fq2 > 3 * fq0


def test_deferred_pause_resume_and_abort(tmp_path):
    plan = plans.measurement(range(CAMERAS))

    async def scenario():
        async with running_dome(tmp_path, timing_scale=0.01) as dome:
            states = []

            def emit(event):
                if event["event"] == "progress" and event["done"] == 3:
                    engine.request_pause()
                if event["event"] == "state":
                    states.append(event["state"])
                    if event["state"] == "paused":
                        asyncio.get_running_loop().call_later(0.1, engine.resume)

            engine = Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "a"), plan, options=FAST, emit=emit)
            report = await engine.run()
            # Abort mid-run: the engine stops at the boundary, the rig ends disarmed.
            def emit_abort(event):
                if event["event"] == "progress" and event["done"] == 2:
                    second.abort()

            second = Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "b"), plan, options=FAST,
                            emit=emit_abort)
            aborted = await second.run()
            return report, states, aborted, dome.controller.state

    report, states, aborted, final_state = run(scenario())
    assert report.status == "complete"
    assert states[:3] == ["running", "paused", "running"]
    # Steps already captured when the abort came are still written (at most the writer's backlog).
    assert aborted.status == "aborted" and 2 <= aborted.steps_done <= 2 + MAX_PENDING_WRITES + 1
    assert final_state == State.IDLE
    records = CaptureStore(tmp_path / "b").records()
    assert records[-1]["type"] == "end" and records[-1]["status"] == "aborted"


@pytest.mark.parametrize("interlock", [Interlock.DOOR_OPEN, Interlock.CAPACITOR_FAULT])
def test_interlock_suspends_and_the_run_resumes(tmp_path, interlock):
    plan = plans.measurement(range(CAMERAS))
    faults = FaultPlan(interlock_after_fires={5: interlock}, interlock_clear_after_s=0.3)

    async def scenario():
        async with running_dome(tmp_path, faults=faults) as dome:
            return await Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan, options=FAST).run()

    report = run(scenario())
    assert report.status == "complete" and report.suspensions == 1
    assert_capture_complete(tmp_path / "cap", plan)
    kinds = [r["type"] for r in CaptureStore(tmp_path / "cap").records()]
    assert "suspended" in kinds and "resumed" in kinds


@pytest.mark.parametrize("fault", ["misfire", "missing-frame", "truncated-frame"])
def test_a_bad_step_is_retried_and_nothing_is_lost(tmp_path, fault):
    plan = plans.measurement(range(CAMERAS))
    faults = FaultPlan(misfire_sequences={fire_sequence(3)} if fault == "misfire" else set())

    async def scenario():
        async with running_dome(tmp_path, faults=faults) as dome:
            if fault != "misfire":
                dome.virtual_cameras.faults[fault.split("-")[0]].add((fire_sequence(3), "c002"))
            report = await Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan,
                                  options=FAST).run()
            return report, dome.controller.flash_count

    report, flashes = run(scenario())
    assert report.status == "complete" and report.retries == 1
    expected = {"misfire": "misfired", "missing-frame": "no frame", "truncated-frame": "no frame"}[fault]
    assert expected in report.problems[0] and plan.steps[3].key in report.problems[0]
    store, steps = assert_capture_complete(tmp_path / "cap", plan)
    retried = next(r for r in steps if r["step"]["index"] == 3)
    assert retried["attempts"] == 2
    assert flashes == len(plan.steps) + 1  # the failed attempt's flash, and no other extra one


@pytest.mark.parametrize("faults", [
    FaultPlan(drop_replies={7, 20}),  # replies lost: the client checks ACCEPTED_SEQUENCE, never fires twice
    FaultPlan(reply_delay_s=0.01),
    FaultPlan(busy_writes={2, 3, 9}),  # DEVICE_BUSY: backed off and re-sent
], ids=["dropped-replies", "delayed-replies", "controller-busy"])
def test_transport_faults_are_absorbed_without_double_firing(tmp_path, faults):
    plan = plans.measurement(range(CAMERAS))

    async def scenario():
        async with running_dome(tmp_path, faults=faults, timeout_s=0.2) as dome:
            report = await Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan,
                                  options=FAST).run()
            return report, dome.controller.flash_count

    report, flashes = run(scenario())
    assert report.status == "complete", report.message
    assert flashes == len(plan.steps)
    assert_capture_complete(tmp_path / "cap", plan)


def test_refused_commands_name_the_cause(tmp_path):
    async def scenario():
        async with running_dome(tmp_path) as dome:
            await dome.client.connect()
            with pytest.raises(ControllerError, match="illegal value"):
                await dome.client.arm(light=99, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
            with pytest.raises(ControllerError, match="device failure"):
                await dome.client.fire()  # not armed
            dome.controller.trip(Interlock.OVER_TEMPERATURE)
            with pytest.raises(ControllerError, match="OVER_TEMPERATURE"):
                await dome.client.arm(light=0, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)

    run(scenario())


def test_a_controller_that_stops_answering_fails_the_run_clearly(tmp_path):
    plan = plans.measurement(range(CAMERAS))

    async def scenario():
        async with running_dome(tmp_path, timeout_s=0.1) as dome:
            dome.controller.faults.drop_replies = set(range(30, 10_000))
            return await Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan, options=FAST).run()

    report = run(scenario())
    assert report.status == "failed"
    assert "did not answer for 2 s" in report.message and "resumed from its journal" in report.message
    records = CaptureStore(tmp_path / "cap").records()
    assert any(r["type"] == "suspended" and r["reason"].startswith("link lost") for r in records)
    completed = [r for r in records if r["type"] == "step"]
    assert 0 < len(completed) < len(plan.steps)
    assert records[-1]["type"] == "end" and records[-1]["status"] == "failed"
    assert np.all([len(r["frames"]) == CAMERAS for r in completed])  # what was journalled is whole


def test_a_link_that_goes_silent_for_a_while_suspends_the_run_which_then_completes(tmp_path):
    """Replies 30..130 never come (each a timeout of its own); the run suspends for the lost link,
    resumes by itself when the controller answers again, and completes every step."""
    plan = plans.measurement(range(CAMERAS))
    events = []

    async def scenario():
        async with running_dome(tmp_path, timeout_s=0.1) as dome:
            dome.controller.faults.drop_replies = set(range(30, 130))
            engine = Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan,
                            options=dataclasses.replace(FAST, link_lost_timeout_s=30.0, heartbeat_s=1.0),
                            emit=events.append)  # heartbeats slow: the dropped replies are the reads'
            return await engine.run(), dome.client.link.reconnects

    report, reconnects = run(scenario())
    assert report.status == "complete", report.message
    assert report.steps_done == len(plan.steps) and report.suspensions >= 1
    assert reconnects >= 1  # a fresh connection after the silence: no stale reply can be read
    assert any(e.get("state") == "suspended" and e["reason"].startswith("link lost") for e in events)
    records = CaptureStore(tmp_path / "cap").records()
    assert any(r["type"] == "resumed" and r["reason"] == "link" for r in records)


def test_a_torn_journal_line_is_cut_and_the_run_resumes(tmp_path):
    """A crash mid-append leaves half a line; the next run must not glue its records to it."""
    plan = plans.measurement(range(CAMERAS))

    async def scenario(stop_after):
        async with running_dome(tmp_path) as dome:
            def emit(event):
                if stop_after and event["event"] == "progress" and event["done"] == stop_after:
                    engine.abort()

            engine = Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan, options=FAST, emit=emit)
            return await engine.run()

    first = run(scenario(4))
    assert first.status == "aborted"
    journal = tmp_path / "cap" / "journal.jsonl"
    with open(journal, "ab") as f:
        f.write(b'{"type":"step","step":{"ind')  # the crash
    second = run(scenario(None))
    assert second.status == "complete"
    assert_capture_complete(tmp_path / "cap", plan)


def test_a_power_cycled_controller_does_not_get_sequence_numbers_again(tmp_path):
    """The simulator powers down mid-capture (a new one has a new BOOT_ID and ACCEPTED_SEQUENCE 0), with a
    trigger of the old boot left uncollected in the spool; the resumed run numbers on past the journal."""
    plan = plans.measurement(range(CAMERAS))
    capture = tmp_path / "cap"

    async def scenario():
        async with running_dome(tmp_path) as dome:
            first_boot = dome.controller.boot_id
            engine = None

            def stop_after_five(event):
                if event.get("event") == "progress" and event["done"] == 5:
                    engine.abort()
            engine = Engine(dome.client, dome.cameras, CaptureStore(capture), plan, options=FAST,
                            emit=stop_after_five)
            assert (await engine.run()).status == "aborted"
            await dome.client.arm(light=0, flash_quantity=FlashQuantity.FQ2, iso=50, exposure_us=5000)
            stale = await dome.client.fire()  # its frames are never collected: the spool keeps them
        async with running_dome(tmp_path) as dome:  # power-up: a new boot identity, sequences from 0
            assert dome.controller.boot_id != first_boot
            report = await Engine(dome.client, dome.cameras, CaptureStore(capture), plan, options=FAST).run()
            return first_boot, dome.controller.boot_id, stale, report

    first_boot, second_boot, stale, report = run(scenario())
    assert report.status == "complete"
    _, steps = assert_capture_complete(capture, plan)  # every frame labelled by its own trigger's light
    records = CaptureStore(capture).records()
    restarted = [r for r in records if r["type"] == "controller-restarted"]
    assert [(r["previous"], r["boot_id"]) for r in restarted] == [(first_boot, second_boot)]
    by_boot = {}
    for r in steps:
        by_boot.setdefault(r["controller"]["boot_id"], []).append(r["controller"]["sequence"])
    assert sorted(by_boot) == sorted([first_boot, second_boot])
    assert min(by_boot[second_boot]) > max(max(by_boot[first_boot]), stale)  # no number came again
    sequences = [r["controller"]["sequence"] for r in steps]
    assert len(set(sequences)) == len(sequences)
    quarantined = [r["entries"] for r in records if r["type"] == "spool-quarantined"]
    assert quarantined and quarantined[0][0].endswith(spool_entry(first_boot, stale))  # moved aside at run start
    assert (tmp_path / "spool" / quarantined[0][0] / "complete.json").exists()


def test_a_frame_file_damaged_again_after_it_was_captured_again_stops_the_run_with_its_name(tmp_path):
    """A disk that damages one step's file whenever it is written: the check before the manifest catches it,
    the step is captured again once, the file is damaged again, and the run fails naming the file; the
    manifest does not list that step."""
    plan = plans.measurement(range(CAMERAS), loops=[(FlashQuantity.FQ0, 50)])
    bad = plan.steps[2]

    class FailingDisk(CaptureStore):
        def write_step(self, step, frames, **kwargs):
            record = super().write_step(step, frames, **kwargs)
            if step.index == bad.index:  # after the commit: the bytes on disk change
                path = self.root / record["file"]
                data = bytearray(path.read_bytes())
                data[-1] ^= 1
                path.write_bytes(bytes(data))
            return record

    async def scenario():
        async with running_dome(tmp_path) as dome:
            report = await Engine(dome.client, dome.cameras, FailingDisk(tmp_path / "cap"), plan, options=FAST).run()
            return report, await dome.client.status()

    report, final = run(scenario())
    assert report.status == "failed" and f"frames/{bad.key}.npy" in report.message
    assert final.state == State.IDLE  # made safe
    store = CaptureStore(tmp_path / "cap")
    damaged = [r for r in store.records() if r["type"] == "frame-damaged"]
    assert [(r["when"], r["step"]) for r in damaged] == [("end", bad.key), ("end", bad.key)]
    assert sorted(store.completed_steps()) == [s.index for s in plan.steps if s is not bad]
    manifest = json.loads((tmp_path / "cap" / "manifest.json").read_text())
    assert manifest["status"] == "failed" and manifest["steps_completed"] == len(plan.steps) - 1
    assert bad.key not in [s["key"] for s in manifest["steps"]]
    assert report.steps_done == len(plan.steps) - 1
