"""`companion bench`: the pipeline against peer velocity estimators, speed and accuracy."""

from companion.bench.run import main

__all__ = ["main"]
