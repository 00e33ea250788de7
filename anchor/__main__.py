"""`python -m anchor`: the same as `isapf anchor`."""

import sys

from isapf.nodes_cli import role_main

sys.exit(role_main("anchor"))
