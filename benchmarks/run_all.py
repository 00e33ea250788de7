"""Run every benchmark once (`make bench`): the Fig. 4 study, the swarm, faults and view.

Each benchmark times its own baseline in the same run and writes benchmarks/results/*.json;
BENCHMARKS.md is written from those numbers by hand, with the date and load they were taken at.
The machine should be otherwise idle: the numbers are ratios, but two cores are easily shared.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    code = 0
    for script, args in (
        ("bench_fig4.py", []),
        ("bench_swarm.py", []),
        ("bench_faults.py", []),
        ("bench_view.py", []),
    ):
        path = HERE / script
        if not path.exists():
            print(f"(skipping {script}: not present)")
            continue
        print(f"== {script}", flush=True)
        code |= subprocess.call([sys.executable, str(path), *args])
    return code


if __name__ == "__main__":
    sys.exit(main())
