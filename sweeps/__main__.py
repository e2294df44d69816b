"""`python -m sweeps FILE.toml …`: the same as `bivo sweep`."""

import sys

from sweeps.runner import sweep_main

sys.exit(sweep_main())
