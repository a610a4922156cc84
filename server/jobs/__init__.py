"""Jobs of the processing queue as the API shows them: list, detail with log, retry and cancel."""
