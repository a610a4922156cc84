"""The job queue, its workers and the processing pipeline (``docs/workers.md``)."""
