"""The lab's persistence, shared by every process (API, workers, scheduler, rig monitor): settings, the engine and
sessions, the models, the blob store and the one :func:`store.events.publish` for events.

``server`` and ``workers`` both import ``store``; ``store`` imports neither (the contracts in pyproject.toml).
"""
