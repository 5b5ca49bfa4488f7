"""Only the compiled planners; everything else about the package is in pyproject.toml."""
from setuptools import Extension, setup

# A fused multiply-add would round differently from the Python oracles.
FLAGS = ["-ffp-contract=off"]

setup(
    ext_modules=[
        # No compiler: install anyway; services.core.planning falls back to Python with a warning.
        Extension("services.core._astar", ["services/core/_astar.c"], extra_compile_args=FLAGS, optional=True),
        Extension("services.core._dstar", ["services/core/_dstar.c"], extra_compile_args=FLAGS, optional=True),
    ]
)
