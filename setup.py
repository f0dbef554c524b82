"""Packages of the dg_plugin distribution (the rest of the metadata is in setup.cfg).

The library ``dg_plugin`` and the Hydra application around it. The application's folders are
the top-level ``conf/``, ``datamodules/`` and ``callbacks/`` of a checkout; a wheel installs
them as ``dg_plugin/_app/<folder>``, so that no generic top-level name (another distribution's
``callbacks``) is written into site-packages. ``dg_plugin.runs.use_app`` puts that folder on
``sys.path`` for the dg-* commands, as ``python train.py`` does with a checkout.
"""

from setuptools import find_packages, setup

APP_FOLDERS = ("conf", "datamodules", "callbacks")

setup(
    packages=find_packages(include=["dg_plugin", "dg_plugin.*"])
    + [f"dg_plugin._app.{folder}" for folder in APP_FOLDERS],
    package_dir={f"dg_plugin._app.{folder}": folder for folder in APP_FOLDERS},
)
