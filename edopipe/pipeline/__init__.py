"""Pipelines: the stage registry and parameter checks, pipeline files, the runner, status and code
versions."""
