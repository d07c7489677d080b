"""edopipe: data and training toolchain for learning cloth elasticity from graph dynamics."""

__version__ = "0.1.0"

__all__ = ["__version__"]
