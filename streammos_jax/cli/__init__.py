"""The train and evaluate commands (cli.train, cli.evaluate): argument handling only.

Flag errors and user errors (`errors.USER_ERRORS`) become one line on stderr, never a traceback;
the command bodies live in their folders (training.train_loop.train, evaluation.command). The top
layer of the package: nothing else in it imports cli.
"""
from __future__ import annotations

from streammos_jax.cli.common import fail  # noqa: F401
from streammos_jax.cli.evaluate import run_evaluate  # noqa: F401
from streammos_jax.cli.train import run_train  # noqa: F401
from streammos_jax.errors import USER_ERRORS  # noqa: F401

