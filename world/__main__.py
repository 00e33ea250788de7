"""`python -m world`: the same as `isapf world`."""

import sys

from isapf.nodes_cli import role_main

sys.exit(role_main("world"))
