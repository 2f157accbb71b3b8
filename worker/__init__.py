"""Celery workers: the one task that runs a job through ``pipeline.detect_changes``."""
