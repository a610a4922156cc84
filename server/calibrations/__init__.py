"""Rig calibrations, geometric and radiometric: versioned per rig and kind, the one in force at a date."""
