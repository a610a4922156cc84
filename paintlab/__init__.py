"""The ``paintlab`` command: the one entry point to every part of the lab software."""
