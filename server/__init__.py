"""The paintlab lab service: REST API, authentication, rig monitor (see server/README.md); persistence: store/."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("paintlab")
except PackageNotFoundError:  # running from a checkout without an install
    __version__ = "0.0.0"
