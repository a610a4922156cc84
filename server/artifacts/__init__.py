"""Artifacts of a material (bundles, fit JSON, EXR, renders): upload to the blob store, download with ETag."""
