"""Scheduled batch reprocessing: schedules (cron, stage, material filter), their runs and reports."""
