"""The train and evaluate commands (cli.train, cli.evaluate): argument handling only.

Flag errors and user errors (`errors.USER_ERRORS`) become one line on stderr, never a traceback;
the command bodies live in their folders (training.train_loop.train, evaluation.command). The top
layer of the package: nothing else in it imports cli. Each runs as a module too
(`python -m streammos_jax.cli.train`), so this file imports neither.
"""
