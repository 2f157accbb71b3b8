"""The REST job queue in front of the pipeline (FastAPI + Celery over Redis + SQLAlchemy).

This package never imports open3d, torch or any pipeline module but ``pipeline.config``
(pure pydantic); the heavy work happens in ``worker/``, which imports ``pipeline``.
"""
