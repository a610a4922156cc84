"""The simulated controller behind real Modbus: TCP, or RTU on a serial port (a pty).

pymodbus's server is used here only, in the simulator; the daemon's side of the wire is
:mod:`rig_driver.modbus`, and both are tested against peers that are not pymodbus.
"""

from __future__ import annotations

import asyncio
import logging

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from rig_driver.registers import HOLDING_COUNT, INPUT_COUNT, UNIT_ID
from rig_driver.sim.controller import SimulatedController

log = logging.getLogger(__name__)

READ_HOLDING, READ_INPUT, WRITE_SINGLE, WRITE_MULTIPLE = 3, 4, 6, 16


def _device(controller: SimulatedController) -> SimDevice:
    async def action(function_code, start_address, address, count, registers, values):
        controller.requests += 1
        faults = controller.faults
        if controller.requests in faults.drop_replies:
            await asyncio.sleep(3600)  # the reply never comes: the client's timeout fires
        if faults.reply_delay_s:
            await asyncio.sleep(faults.reply_delay_s)
        if function_code == READ_INPUT:
            registers[:INPUT_COUNT] = controller.input_registers()
            return None
        if function_code == READ_HOLDING:
            registers[:HOLDING_COUNT] = controller.holding
            return None
        if function_code in (WRITE_SINGLE, WRITE_MULTIPLE) and values is not None:  # None: FC6's read-back
            code = controller.write_holding(address, list(values))
            return None if code is None else ExcCodes(code)  # pymodbus ignores a plain int
        return None

    def block(count):
        return [SimData(0, count=count, values=0, datatype=DataType.REGISTERS)]

    bits = [SimData(0, count=16, values=False, datatype=DataType.BITS)]
    return SimDevice(id=UNIT_ID, simdata=(bits, bits, block(HOLDING_COUNT), block(INPUT_COUNT)), action=action)


def tcp_server(controller: SimulatedController, host: str, port: int) -> ModbusTcpServer:
    return ModbusTcpServer(_device(controller), address=(host, port))


def rtu_server(controller: SimulatedController, port: str, baudrate: int = 115200) -> ModbusSerialServer:
    return ModbusSerialServer(_device(controller), framer=FramerType.RTU, port=port, baudrate=baudrate,
                              bytesize=8, parity="N", stopbits=1)
