"""The simulated dome: a controller twin behind real Modbus, and a virtual camera array."""
