"""The compiled parts of the package: the estimator's Kalman equations (twin/stream/_kalman.c)
and the ResMLP operator's batch-1 forward (twin/operator/_resmlp.c).

Everything else is declared in pyproject.toml. Both extensions are optional: without a C
compiler the package installs without them and the numpy equations run instead.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("twin.stream._kalman", ["twin/stream/_kalman.c"], optional=True),
        Extension("twin.operator._resmlp", ["twin/operator/_resmlp.c"], optional=True),
    ]
)
