"""``python -m itps_jax.train``: see :mod:`itps_jax.train.cli`."""

import sys

from itps_jax.train.cli import main

sys.exit(main())
