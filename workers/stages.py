"""The pipeline's job kinds (filled in by workers/pipeline.py)."""
