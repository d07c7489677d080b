"""The built-in stages, one module each; :func:`register_builtin` registers them all."""

from edopipe.pipeline.stages.builtin import register_builtin

__all__ = ["register_builtin"]
