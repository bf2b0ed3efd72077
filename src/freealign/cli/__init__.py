"""The ``freealign`` command line (``freealign --help``; also ``python -m freealign``)."""

from freealign.cli.main import main

__all__ = ["main"]
