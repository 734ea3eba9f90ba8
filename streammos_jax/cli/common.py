"""What the train and evaluate commands share: the old override spelling and one-line errors."""
from __future__ import annotations

import sys


def fail(msg: str) -> int:
  """Prints `msg` on stderr; returns the exit status 1."""
  print(msg, file=sys.stderr)
  return 1
