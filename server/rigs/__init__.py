"""Rigs (domes and their daemons): schemas, service functions, routes, and the daemon's live status."""
