"""python -m streammos_jax.synthetic.realism: the realism report (`report.main`)."""
import sys

from streammos_jax.synthetic.realism.report import main

if __name__ == "__main__":
  sys.exit(main())
