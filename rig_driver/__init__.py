"""The rig daemon: drives the dome controller over Modbus and sequences the captures."""
