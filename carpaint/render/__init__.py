"""The offline renderer: environment maps, the car-paint BSDF, scenes, the MIS integrator, tone mapping.

``docs/rendering.md`` describes the whole; each module's docstring its part.
"""
