"""Sweeps on a Dask cluster (isapf.pool, executor "dask"): the same rows, bit for bit, as the
local sweep, also when a worker is killed mid-sweep (the scheduler reruns its batch)."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

from isapf.sweep import RUNS_FILE, SWEEP_FILE, run_sweep  # noqa: E402

SCEN = "noncollaborative"
GRID = dict(zis_values=[0.0, 0.5], runs=3, positions_list=["true", "estimated"], seed=9)
KW = dict(progress=False, plots=False, grid={"max_steps": [200]}, batch=1)


def _rows(d: Path) -> dict[tuple, dict]:
    out = {}
    for line in (d / RUNS_FILE).read_text().splitlines():
        r = json.loads(line)
        k = (json.dumps(r["cell"], sort_keys=True), r["run"])
        assert k not in out, f"duplicate row {k}"
        out[k] = {a: v for a, v in r.items() if a != "wall_s"}
    return out


def _summary(d: Path) -> list[dict]:
    return json.loads((d / SWEEP_FILE).read_text())["rows"]


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    d = tmp_path_factory.mktemp("local")
    run_sweep(SCEN, **GRID, out_dir=d, **KW)
    return d


@pytest.mark.slow
def test_localcluster_with_2_workers_equals_the_local_sweep(local, tmp_path):
    s = run_sweep(SCEN, **GRID, out_dir=tmp_path / "dask", jobs=2, executor="dask", **KW)
    assert s["executor"] == "dask" and s["missions_run"] == 12
    assert _rows(tmp_path / "dask") == _rows(local)
    assert _summary(tmp_path / "dask") == _summary(local)


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_loses_nothing(local, tmp_path):
    out = tmp_path / "killed"
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    killed: list[int] = []
    try:
        with distributed.Client(cluster) as client:
            pids = client.run(os.getpid)  # worker address -> pid

            def kill_one_when_busy() -> None:
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:
                    busy = [w for w, ts in client.processing().items() if ts and w in pids]
                    if (out / RUNS_FILE).exists() and busy:
                        pid = pids[busy[0]]
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
                        return
                    time.sleep(0.01)

            t = threading.Thread(target=kill_one_when_busy, daemon=True)
            t.start()
            s = run_sweep(SCEN, **GRID, out_dir=out, scheduler=cluster.scheduler_address, **KW)
            t.join(5)
    finally:
        cluster.close()
    assert killed, "no worker was busy to be killed"
    assert s["missions_run"] == 12
    assert _rows(out) == _rows(local)  # nothing lost, nothing twice
    assert _summary(out) == _summary(local)
