"""``paintlab rig sim --truth DIR`` writes its truth at start and after every trigger, atomically, so a
simulator killed with SIGKILL still leaves it (docs/rig-protocol.md, section 12). A real process, real TCP."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys

import pytest

from paintlab.net import free_port
from rig_driver.controller import ControllerClient
from rig_driver.modbus import ModbusLink
from rig_driver.registers import FlashQuantity

CAMERAS = 3


@pytest.mark.timeout(60)
def test_a_killed_simulator_still_has_its_truth(tmp_path):
    port = free_port()
    truth = tmp_path / "truth" / "simulator-truth.json"
    sim = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "rig", "sim", "--tcp", f"127.0.0.1:{port}",
                            "--spool", str(tmp_path / "spool"), "--cameras", str(CAMERAS), "--frame", "12x9",
                            "--timing-scale", "0", "--render-workers", "0", "--truth", str(truth.parent)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    async def fire_twice() -> list[int]:
        client = ControllerClient(ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=0.5))
        try:
            await client.connect()
            await client.heartbeat()
            fired = []
            for light, fq in ((0, FlashQuantity.FQ2), (2, FlashQuantity.FQ0)):
                await client.arm(light=light, flash_quantity=fq, iso=50, exposure_us=5000, timeout_s=5)
                fired.append(await client.fire(timeout_s=5))
            return fired
        finally:
            client.close()

    try:
        assert "simulated dome" in sim.stdout.readline()
        at_start = json.loads(truth.read_text())  # there before any trigger
        fired = asyncio.run(asyncio.wait_for(fire_twice(), 30))
        os.kill(sim.pid, signal.SIGKILL)
        assert sim.wait(timeout=10) == -signal.SIGKILL
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait(timeout=10)
    assert at_start["flash_energies_by_sequence"] == {} and len(at_start["cameras"]) == CAMERAS
    after = json.loads(truth.read_text())
    assert sorted(after["flash_energies_by_sequence"]) == sorted(str(s) for s in fired)
    energies = [after["flash_energies_by_sequence"][str(s)] for s in fired]
    assert energies[0] > energies[1] > 0  # FQ2's energy, then FQ0's
    assert after["cameras"] == at_start["cameras"]
    assert [p.name for p in truth.parent.iterdir()] == [truth.name]  # no temporary file left behind
