"""Shared fixtures: bundles of the virtual paint, rendered once per test session."""

from __future__ import annotations

import pytest
from hypothesis import settings

from carpaint import bundle, extract, synth
from carpaint.virtual_paint import preset

pytest_plugins = ["plugins.database"]  # the test database of every suite (tests/plugins/database.py)

settings.register_profile("paintlab", derandomize=True, max_examples=50, deadline=None, database=None)
settings.load_profile("paintlab")


@pytest.fixture(scope="session")
def make_bundle(tmp_path_factory):
    """make_bundle(preset, cameras=40, resolution=32, noise=0.0, flakes=True, seed=1) -> Bundle.

    Bundles are rendered once per session and shared; tests must not modify them.
    """
    cache = {}

    def make(name: str, *, cameras: int = 40, resolution: int = 32, noise: float = 0.0,
             flakes: bool = True, seed: int = 1) -> bundle.Bundle:
        key = (name, cameras, resolution, noise, flakes, seed)
        if key not in cache:
            root = tmp_path_factory.mktemp(f"{name}-{cameras}-{resolution}")
            synth.synthesize(preset(name), root, geometry=synth.dome(cameras),
                             resolution=(resolution, resolution), noise=noise, flakes=flakes, seed=seed)
            cache[key] = bundle.open_bundle(root)
        return cache[key]

    return make


@pytest.fixture(scope="session")
def make_samples(make_bundle):
    """make_samples(...same arguments as make_bundle) -> (Bundle, Samples), cached."""
    cache = {}

    def make(name: str, **kwargs):
        key = (name, tuple(sorted(kwargs.items())))
        if key not in cache:
            b = make_bundle(name, **kwargs)
            cache[key] = (b, extract.extract(b))
        return cache[key]

    return make
