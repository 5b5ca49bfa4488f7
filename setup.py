"""Only the compiled seeker A*; everything else about the package is in pyproject.toml."""
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "services.core._astar",
            ["services/core/_astar.c"],
            # A fused multiply-add would round f differently from the Python oracle.
            extra_compile_args=["-ffp-contract=off"],
            # No compiler: install anyway; services.core.planning falls back to Python with a warning.
            optional=True,
        )
    ]
)
