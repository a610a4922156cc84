"""A trigger that is aborted, or stopped by an interlock, after the cameras fired never completes and
delivers no spool entry (docs/rig-protocol.md, sections 3.3 and 11.3), over a real Modbus TCP socket."""

from __future__ import annotations

import asyncio

from simdome import running_dome

from rig_driver.cameras import spool_entry
from rig_driver.registers import Command, FlashQuantity, Interlock, State


def test_aborted_and_tripped_triggers_leave_no_spool_entry(tmp_path):
    spool = tmp_path / "spool"

    async def trigger(dome):
        client = dome.client
        await client.heartbeat()
        await client.arm(light=1, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
        sequence = await client.command(Command.FIRE)
        await client.wait_until(lambda s: s.state == State.READING_OUT, timeout_s=5, what="READING_OUT")
        return sequence

    async def scenario():
        async with running_dome(tmp_path, cameras=4, timing_scale=1.0) as dome:
            client = dome.client
            await client.connect()
            seen = {}
            # ABORT once the entry is complete on disk, during the readout that follows it
            sequence = await trigger(dome)
            boot = dome.controller.boot_id
            while not (spool / spool_entry(boot, sequence) / "complete.json").exists():
                await asyncio.sleep(0.002)
            await client.abort()
            await asyncio.sleep(0.5)  # past the readout time
            seen["abort"] = sequence, (await client.status()).completed_sequence
            # the door opens as soon as the cameras are triggered, while the frames render
            sequence = await trigger(dome)
            dome.controller.trip(Interlock.DOOR_OPEN)
            await asyncio.sleep(0.5)  # the renderers finish what they started
            seen["trip"] = sequence, (await client.status()).completed_sequence
            dome.controller.clear(Interlock.DOOR_OPEN)
            await client.reset()
            # and a trigger that is not aborted still delivers its frames
            sequence = await trigger(dome)
            await client.wait_until(lambda s: s.completed_sequence == sequence, timeout_s=5, what="completion")
            frames = await dome.cameras.collect(None, sequence, 5, boot_id=boot)
            return seen, sequence, frames, dome.virtual_cameras.camera_ids, boot

    seen, completed, frames, cameras, boot = asyncio.run(asyncio.wait_for(scenario(), 60))
    for case, (sequence, completed_sequence) in seen.items():
        assert completed_sequence != sequence, case  # it never completed
        # and it left nothing a later trigger could be handed
        assert not (spool / spool_entry(boot, sequence)).exists(), case
    assert sorted(frames) == sorted(cameras)
    assert {frame.metadata["boot_id"] for frame in frames.values()} == {boot}
    assert not (spool / spool_entry(boot, completed)).exists()  # collected, then removed
