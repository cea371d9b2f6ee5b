"""Package list only (metadata lives in pyproject.toml).

The command-line app lives in ``cli/`` but installs as ``ltdata_cli``, so no bare top-level
``cli`` module lands in site-packages; the bundled pipeline definitions in ``pipelines/``
install as package data of ``ltdata_pipelines``.
"""
from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["ltdata", "ltdata.*"]) + ["ltdata_cli", "ltdata_pipelines"],
    package_dir={"ltdata_cli": "cli", "ltdata_pipelines": "pipelines"},
    package_data={"ltdata_pipelines": ["*.toml"]},
)
