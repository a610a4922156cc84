"""Fitting the homogeneous car-paint model (eqs. 1-5) to a bundle's samples."""

from carpaint.fit.optimisers import FIT_METHODS
from carpaint.fit.result import FitResult
from carpaint.fit.staged import FitOptions, fit_samples

__all__ = ["FIT_METHODS", "FitOptions", "FitResult", "fit_samples"]
