"""`python -m agent`: the same as `isapf agent`."""

import sys

from isapf.nodes_cli import role_main

sys.exit(role_main("agent"))
