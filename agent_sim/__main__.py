"""`python -m agent_sim` = `agent-sim`."""

import sys

from .cli import main

sys.exit(main())
