"""The determinism contract across CPUs (docs/ARCHITECTURE.md, "Determinism across CPUs").

One machine stands in for many: numpy's run-time dispatch is cut level by level
(`NPY_DISABLE_CPU_FEATURES`), OpenBLAS is told another core type (`OPENBLAS_CORETYPE`) and
glibc is told to pick its libm without FMA (`GLIBC_TUNABLES`). Every run is made here and
compared with the others: no digest is pinned.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

from isapf.provenance import provenance
from tests.swarm_util import run_cli, summary

#: Missions that reach every part of the truth path's maths: the channel and keyed draws,
#: the distributed and joint estimators, the filter, both gradient constructions and
#: objectives, the adaptive weights.
MISSIONS = [
    ("collaborative", 0.4, 1, {}, 0),
    ("noncollaborative", 0.9, 2, {"filter": "ekf", "adapt_is": True}, 400),
    ("swarm-8", 0.3, 3, {"estimator": "joint", "gradient": "paper", "objective": "own"}, 150),
    ("collaborative", 0.6, 4, {"goal_confidence": 0.9, "attraction": "combined"}, 300),
]

_SCRIPT = """
import json, sys
from isapf import engine, scenario
from isapf.params import Options
out = []
for name, z, seed, opts, cap in json.loads(sys.argv[1]):
    scen = scenario.load(name)
    if cap:
        scen = scen.with_params(max_steps=cap)
    r = engine.simulate(scen, Options(**opts), [seed], [z])[0]
    out.append(r.truth_digest)
print(json.dumps(out))
"""


def _digests(env: dict[str, str]) -> list[str]:
    e = {**os.environ, **env}
    p = subprocess.run(
        [sys.executable, "-c", _SCRIPT, json.dumps(MISSIONS)],
        capture_output=True,
        text=True,
        env=e,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _dispatch_levels() -> list[list[str]]:
    """Each way to cut numpy's dispatch from the top: [], [top], [top two], ... (only the
    levels this CPU has: numpy refuses to disable what it did not find)."""
    found = provenance()["numpy"].get("simd_found", [])
    return [found[i:] for i in range(len(found), -1, -1)]


def _settings() -> list[tuple[str, dict[str, str]]]:
    out = [
        (
            f"NPY_DISABLE_CPU_FEATURES={' '.join(cut) or '(none)'}",
            {"NPY_DISABLE_CPU_FEATURES": " ".join(cut)},
        )
        for cut in _dispatch_levels()
    ]
    if platform.machine() in ("x86_64", "AMD64"):
        # Prescott runs on every x86-64 and has other kernels than any AVX2/AVX-512 core
        core = os.environ.get("OPENBLAS_CORETYPE", "")
        other = "Prescott" if core.lower() != "prescott" else "Haswell"
        out.append((f"OPENBLAS_CORETYPE={other}", {"OPENBLAS_CORETYPE": other}))
        out.append(
            (
                "libm without FMA",
                {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F,-AVX2_Usable,-FMA_Usable"},
            )
        )
    return out


def test_one_digest_under_every_dispatch_level_core_type_and_libm() -> None:
    settings = _settings()
    assert len(settings) >= 2, settings
    results = {label: _digests(env) for label, env in settings}
    first = next(iter(results.values()))
    assert len(set(first)) == len(MISSIONS)  # distinct missions give distinct digests
    for label, digests in results.items():
        assert digests == first, f"{label}: {digests} != {first}"


def test_settings_really_change_what_numpy_and_blas_do() -> None:
    """The test above would pass vacuously if the environment variables did nothing: check
    that they change numpy's own log and OpenBLAS's inverse here (where the CPU has more than
    one dispatch level and the machine is x86-64)."""
    script = (
        "import numpy as np, hashlib; x = np.linspace(0.01, 50, 100001);"
        "a = np.random.default_rng(0).normal(size=(64, 6, 6));"
        "a = a @ a.transpose(0, 2, 1) + np.eye(6); h = lambda v: hashlib.sha256(v.tobytes());"
        "print(h(np.log(x)).hexdigest(), h(np.linalg.inv(a)).hexdigest())"
    )

    def run(env: dict[str, str]) -> list[str]:
        p = subprocess.run(
            [sys.executable, "-c", script],
            capture_output=True,
            text=True,
            env={**os.environ, **env},
        )
        assert p.returncode == 0, p.stderr
        return p.stdout.split()

    levels = _dispatch_levels()
    base = run({})
    if any(lv in ("X86_V4", "AVX512_ICL", "AVX512_SKX") for lv in levels[-1]):
        assert run({"NPY_DISABLE_CPU_FEATURES": " ".join(levels[-1])})[0] != base[0]
    if platform.machine() not in ("x86_64", "AMD64"):
        pytest.skip("OpenBLAS core types are x86-64's")
    core = os.environ.get("OPENBLAS_CORETYPE", "")
    other = "Prescott" if core.lower() != "prescott" else "Haswell"
    assert run({"OPENBLAS_CORETYPE": other})[1] != base[1]


def test_processes_with_less_simd_equal_inprocess(tmp_path) -> None:
    """Agents and world over processes, with numpy cut to its baseline and another BLAS core,
    against the in-process engine with everything this CPU has."""
    cut = " ".join(_dispatch_levels()[-1])
    common = ["--zis", "0.4", "--seed", "1", "--max-steps", "250", "--rmse-samples", "0"]
    common += ["--no-plots", "--quiet"]
    run_cli(
        ["run", "collaborative", "--engine", "inprocess", "--out", str(tmp_path / "a"), *common]
    )
    env = {"NPY_DISABLE_CPU_FEATURES": cut}
    if platform.machine() in ("x86_64", "AMD64"):
        env["OPENBLAS_CORETYPE"] = "Prescott"
    run_cli(["run", "collaborative", "--out", str(tmp_path / "b"), *common], env=env, timeout=600)
    a, b = summary(tmp_path / "a"), summary(tmp_path / "b")
    assert b["steps"] == a["steps"] == 250
    assert b["truth_digest"] == a["truth_digest"]
    assert b["provenance"]["numpy"].get("disabled") == (cut or None)


def test_provenance_in_both_engines(tmp_path) -> None:
    run_cli(
        [
            "run",
            "noncollaborative",
            "--engine",
            "inprocess",
            "--max-steps",
            "20",
            "--out",
            str(tmp_path / "a"),
            "--no-plots",
            "--quiet",
            "--rmse-samples",
            "0",
        ]
    )
    p = summary(tmp_path / "a")["provenance"]
    for key in (
        "isapf",
        "command",
        "started_utc",
        "python",
        "numpy",
        "blas",
        "eclipse_zenoh",
        "libc",
        "cpu",
    ):
        assert key in p, key
    assert "simd_found" in p["numpy"] and p["numpy"]["version"]
    assert "--max-steps 20" in p["command"]
    assert p["started_utc"].endswith("Z")
