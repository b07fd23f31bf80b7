"""``python -m experiments.fidelity`` (see :mod:`experiments.fidelity.run`)."""

import sys

from experiments.fidelity.run import main

sys.exit(main())
