"""The version: its one source (pyproject.toml reads it; `evagate.__version__` re-exports it)."""

__version__ = "0.1.0"
