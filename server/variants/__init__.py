"""Variants of fitted models (edited colour tables, combinations): schemas, service functions, routes."""
