"""The errors that mean bad input: the command lines print them as one line, never a traceback."""
from __future__ import annotations


class DataError(ValueError):
  """Bad or missing data files (the message names the file)."""


class CheckpointError(RuntimeError):
  """A checkpoint is missing, unreadable, or from another configuration."""


class ConfigError(ValueError):
  """A bad config file, override or value."""


class TrainingError(RuntimeError):
  """Training cannot go on (non-finite loss, missing stage-1 checkpoint, ...)."""


USER_ERRORS: tuple[type, ...] = (DataError, CheckpointError, ConfigError, TrainingError, FileNotFoundError)
