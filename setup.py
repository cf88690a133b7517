"""The compiled part of the package: the estimator's Kalman equations (twin/stream/_kalman.c).

Everything else is declared in pyproject.toml. The extension is optional: without a C compiler
the package installs without it and the estimator runs its numpy equations instead.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("twin.stream._kalman", ["twin/stream/_kalman.c"], optional=True),
    ]
)
