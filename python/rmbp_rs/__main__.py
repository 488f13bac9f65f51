"""`python -m rmbp_rs` is the `rmbp` command."""

import sys

from rmbp_rs.cli import main

sys.exit(main())
