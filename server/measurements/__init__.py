"""Measurements: a capture of a sample on a rig, started and controlled through its daemon, then processed."""
