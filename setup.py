"""Packaging beyond pyproject.toml: configs/ (the named experiments) ships inside the wheel as
controlvla_jax/configs/, so `--config tiny` resolves from an installed package too.

pyproject.toml alone cannot map a folder outside the package into it: `package-dir` only applies
to packages that are listed, and `packages.find` does not list a mapped one.
"""

from setuptools import find_packages, setup

setup(
  packages=find_packages(include=["controlvla_jax*"]) + ["controlvla_jax.configs"],
  package_dir={"controlvla_jax.configs": "configs"},
)
