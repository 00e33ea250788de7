"""`isapf run --engine processes`: a whole swarm of OS processes on one machine.

Starts the embedded router (or joins one), opens its own session to record everything, then
starts the world, one process per anchor and one per agent; shows progress; writes the run
directory; and stops every process it started: at the end, on Ctrl-C, and when the world or
the router dies. Children also die with the launcher (PR_SET_PDEATHSIG), so none is orphaned.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import zenoh

from isapf.launch_faults import FaultExecutor
from isapf.launch_procs import Child, LaunchError, ProcessGroup, node_argv
from isapf.launch_progress import RunProgress, step_rate_line
from isapf.launch_spec import LaunchSpec
from isapf.options import argv_for
from isapf.protocol import Keys
from isapf.zconfig import message_limit

log = logging.getLogger("isapf.launcher")

__all__ = [
    "Child",
    "FaultExecutor",
    "LaunchError",
    "LaunchSpec",
    "Launcher",
    "ProcessGroup",
    "node_argv",
    "step_rate_line",
]


class Launcher(RunProgress):
    def __init__(self, spec: LaunchSpec) -> None:
        self.spec = spec
        self.swarm = spec.swarm or f"run-{uuid.uuid4().hex[:8]}"
        self.keys = Keys(self.swarm)
        self.procs = ProcessGroup(Path(spec.out) / "logs")
        # every session's message size limit, sized for the run's result (isapf/zconfig.py)
        self.max_message = message_limit(
            len(spec.scen.agents), spec.max_steps or spec.scen.params.max_steps
        )
        self.procs.env["ISAPF_MAX_MESSAGE_SIZE"] = os.environ.get(
            "ISAPF_MAX_MESSAGE_SIZE", str(self.max_message)
        )
        self.session: zenoh.Session | None = None
        self.recorder: Any = None
        self._progress: Any = None
        self._agent_wp: dict[str, str] = {}
        self._n_wp = {a.id: len(a.waypoints) for a in spec.scen.agents}
        self._stop = threading.Event()
        self.faults = FaultExecutor(self)
        self.endpoint = ""
        self.secrets: Any = None  # isapf.secrets.Secrets of a --secure run
        self._last_bar = 0.0
        self._joined: set[tuple[str, str]] = set()  # (role, id) that said hello
        self._started_at: float | None = None  # the world's `started` event (monotonic)
        self._join_shown = (0.0, -1)  # when, and at how many, join progress was last shown
        self._event_group: tuple[str, list[str], float] | None = None
        self.startup_s: float | None = None
        # redraw a few times a second on a terminal, every 10 s in a log file
        self._bar_interval = 0.2 if sys.stderr.isatty() else 10.0

    # -- starting ----------------------------------------------------------------------------
    def start_router(self) -> None:
        from isapf.zsession import endpoint_hostport, free_port, wait_port

        if self.spec.connect:
            self.endpoint = self.spec.connect
            return
        proto = "tls" if self.spec.tls else "tcp"
        listen = self.spec.listen or f"{proto}/127.0.0.1:{free_port()}"
        self.endpoint = listen
        secured: list[str] = []
        if self.spec.secure:
            from isapf.secrets import generate

            Path(self.spec.out).mkdir(parents=True, exist_ok=True)
            os.chmod(self.spec.out, 0o700)  # a secured run's directory is its owner's only
            self.secrets = generate(
                Path(self.spec.out) / "secrets",
                self.spec.scen,
                self.swarm,
                tls=self.spec.tls,
                max_message_size=int(self.procs.env["ISAPF_MAX_MESSAGE_SIZE"]),
            )
            secured = ["--zenoh-config", str(self.secrets.router())]
        self.procs.start(
            "router",
            "router",
            node_argv(
                "router", "--listen", listen, *argv_for("router", self.spec.values()), *secured
            ),
        )
        hp = endpoint_hostport(listen)
        if hp is not None and not wait_port(hp[0], hp[1], timeout=15.0):
            raise LaunchError(
                f"the embedded router did not come up on {listen} "
                f"(see {self.procs.log_dir / 'router-router.log'})"
            )
        print(f"isapf: router {listen}, swarm {self.swarm}", file=sys.stderr, flush=True)

    def _write_endpoint(self) -> None:
        """endpoint.json in the run directory: `isapf ctl/view --run DIR` find the swarm."""
        from isapf.runfind import write_endpoint

        s = self.spec
        write_endpoint(
            Path(s.out), endpoint=self.endpoint, swarm=self.swarm, scenario=s.scen.name, view=s.view
        )

    def open_session(self) -> None:
        from isapf.record_filter import RecordFilter
        from isapf.recorder import Recorder
        from isapf.rundir import meta
        from isapf.zsession import client_config, connect_session

        cfg = client_config(
            [self.endpoint], lease_ms=self.spec.lease_ms, config_file=self._creds("recorder")
        )
        lim = self.procs.env["ISAPF_MAX_MESSAGE_SIZE"]
        cfg.insert_json5("transport/link/rx/max_message_size", lim)  # the result's
        self.session = connect_session(cfg, [self.endpoint], timeout_s=self.spec.join_timeout)
        s = self.spec
        self.recorder = Recorder(
            self.session,
            self.keys,
            Path(s.out) / "recording.mcap",
            meta(
                s.scen,
                s.opts,
                seed=s.seed,
                z_is=s.z_is,
                engine="processes",
                mode=s.mode,
                swarm=self.swarm,
            ),
            on_message=self._on_message,
            admit=RecordFilter.for_session(
                self.session, self.keys, s.scen.agent_ids, s.scen.anchor_ids
            ),
            split_every=s.split_every,
            split_bytes=(s.split_mb << 20) or None,
        ).start()

    def start_nodes(self) -> None:
        s = self.spec
        values = s.values()
        conn = ["--swarm", self.swarm, "--connect", self.endpoint]
        world_args = [s.scenario_arg, *conn, *argv_for("world", values)]
        world_args += ["--fault-executor", "launcher"]
        if s.view is not None:
            self.start_view([*conn, *argv_for("view", values), *self._login("observer")], s.view)
        self.procs.start("world", "world", node_argv("world", *world_args, *self._login("world")))
        for role, nodes in (("anchor", s.scen.anchors), ("agent", s.scen.agents)):
            role_args = argv_for(role, values)
            for n in nodes:
                self.procs.start(
                    role,
                    n.id,
                    node_argv(role, "--id", n.id, *conn, *role_args, *self._login(role, n.id)),
                )

    def _creds(self, role: str, node_id: str | None = None) -> str | None:
        """A node's client config file in a secured run (None otherwise)."""
        return None if self.secrets is None else str(self.secrets.client(role, node_id))

    def _login(self, role: str, node_id: str | None = None) -> list[str]:
        f = self._creds(role, node_id)
        return [] if f is None else ["--zenoh-config", f]

    def secured(self) -> dict[str, Any] | None:
        """What summary.json records of a secured run: TLS or not, the ACL's denials."""
        if self.secrets is None:
            return None
        from isapf.router import log_counts

        counts = log_counts(self.procs.log_dir / "router-router.log") or {}
        return {
            "acl": "default-deny",
            "auth": "user/password",
            "tls": self.spec.tls,
            "secrets": "secrets/",
            "acl_denied": counts.get("acl_denied"),
            # messages above the router's max_message_size, dropped there
            "oversized": counts.get("oversized"),
        }

    def start_view(self, common: list[str], port: int) -> None:
        """`isapf run --view PORT`: an observer process beside the run (it may die: the run
        goes on without it); read-only unless --control; secured, behind the run's token
        (secrets/view-token) and, with --tls, over wss/https with the run's certificate."""
        from isapf import view_cli as vc

        token_file = tls = None
        if self.secrets is not None:
            token_file = vc.write_token(self.secrets.dir)
            if self.spec.tls:
                try:
                    tls = vc.view_tls_files(self.secrets.client("observer"))
                except ValueError as e:  # never a plain view in a --tls run
                    print(f"isapf: view: not started: {e}", file=sys.stderr, flush=True)
                    return
        extra = vc.view_argv(port, control=self.spec.view_control, token_file=token_file, tls=tls)
        argv = [sys.executable, "-m", "isapf.cli", "view", *common, *extra]
        self.procs.start("view", "view", argv)
        tok = vc.read_token(token_file) if token_file is not None else None
        ws = vc.page_url("127.0.0.1", port, tok, tls is not None).replace("http", "ws", 1)
        page = vc.page_url("127.0.0.1", vc.page_port_for(port, None), tok, tls is not None)
        ro = "" if self.spec.view_control else " (read-only; --control for pause/resume/stop)"
        print(f"isapf: view: Foxglove {ws}, page {page}{ro}", file=sys.stderr, flush=True)

    # -- running ---------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from isapf.recorder import finish_run

        s = self.spec
        Path(s.out).mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        interrupted = False
        error: str | None = None
        old_term = signal.getsignal(signal.SIGTERM)
        old_int = signal.getsignal(signal.SIGINT)

        def on_term(_sig: int, _frm: Any) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, on_term)
        # Ctrl-C stops the swarm even when started from a script's background job (a shell
        # starts those with SIGINT ignored, and Python then leaves it ignored)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            self.procs.start_spawner()  # it imports the node code while the router starts
            self.start_router()
            self._write_endpoint()
            self.open_session()
            self.start_nodes()
            if s.progress:
                from tqdm import tqdm

                self._progress = tqdm(
                    total=_bar_total(s),
                    unit="step",
                    file=sys.stderr,
                    dynamic_ncols=True,
                    mininterval=self._bar_interval,
                    desc=f"{s.scen.name} z_is={s.z_is:g}",
                )
            error = self.wait(t0)
        except KeyboardInterrupt:
            interrupted = True
            error = "interrupted"
            self._graceful_stop()
        finally:
            signal.signal(signal.SIGTERM, old_term)
            signal.signal(signal.SIGINT, old_int)
            self.flush_events()
            if self._progress is not None:
                last = self.recorder.last_truth if self.recorder is not None else None
                if last is not None:  # the bar ends where the mission did (it is throttled)
                    self._progress.update(int(last["step"]) - self._progress.n)
                self._progress.close()
            wall = time.monotonic() - t0
            self.procs.stop_all(order=("agent", "anchor", "world"))
            summary = None
            if self.recorder is not None:
                self.recorder.stop_listening()
                summary = finish_run(
                    self.recorder,
                    out=Path(s.out),
                    scen=s.scen,
                    opts=s.opts,
                    seed=s.seed,
                    z_is=s.z_is,
                    mode=s.mode,
                    wall_s=wall,
                    rmse_samples=s.rmse_samples,
                    progress=s.progress and not interrupted,
                    extra_nodes=[
                        {"role": c.role, "id": c.id, "pid": c.pid}
                        for c in self.procs.children.values()
                    ],
                    extra={
                        "swarm": self.swarm,
                        "endpoint": self.endpoint,
                        "launcher_pid": os.getpid(),
                        "error": error,
                        "interrupted": interrupted,
                        "processes": self.procs.history,
                        "executed_faults": self.faults.applied,
                        "startup_s": self.startup_s,
                        "spawner_pid": self.procs.spawner_pid,
                        "secured": self.secured(),
                        "crb_every": s.crb_every,
                    },
                )
                if s.progress:
                    self._say(step_rate_line(summary))
            if self.session is not None:
                with contextlib.suppress(Exception):
                    self.session.close()
            self.procs.stop_all()
        if error and not interrupted and summary is not None and summary.get("aborted"):
            raise LaunchError(error)
        if interrupted:
            raise KeyboardInterrupt
        if error:
            raise LaunchError(error)
        assert summary is not None
        return summary

    def wait(self, t0: float) -> str | None:
        """Until the world's result arrives; returns an error text if the run failed."""
        s = self.spec
        rec = self.recorder
        frozen = False
        while not rec.result_event.wait(0.1):
            self._join_progress(t0)
            if not frozen and self._started_at is not None:
                # the mission runs: what start-up made (modules, the scenario, the swarm's
                # records) leaves the collections. A full pass over it took 30-80 ms every
                # few seconds, holding the recorder, whose session then held up the router
                # (realtime ticks missed by every agent at once)
                gc.freeze()
                frozen = True
            if rec.result_hint.is_set():  # a result was published: ask the world for it
                rec.result_hint.clear()
                if rec.fetch_result(timeout=1.0) is not None:
                    break
            for c in self.procs.exited():
                code = c.popen.returncode if c.popen else None
                if c.role == "world":
                    if rec.fetch_result(timeout=1.0) is not None or rec.result_event.wait(2.0):
                        break
                    return (
                        f"the world process exited with code {code} before the mission "
                        f"ended (see {c.log_path})"
                    )
                if c.role == "router":
                    return f"the router exited with code {code} (see {c.log_path})"
                log.warning("%s %s exited with code %s", c.role, c.id, code)
                print(
                    f"isapf: {c.role} {c.id} exited with code {code} (see {c.log_path})",
                    file=sys.stderr,
                )
                if s.restart == "on-failure" and code not in (0, None):
                    self.procs.restart(c.role, c.id)
            if (
                s.duration is not None
                and self._started_at is not None
                and time.monotonic() - self._started_at >= s.duration
            ):  # the mission's time is up: it stops as if by `isapf ctl stop`
                self._graceful_stop()
                if rec.result is not None or rec.fetch_result(timeout=2.0) is not None:
                    break
            if s.timeout is not None and time.monotonic() - t0 > s.timeout:
                self._graceful_stop()
                return f"the run did not finish within --timeout {s.timeout:g} s"
            if rec.result is not None:
                break
        res = rec.result
        if res is not None and str(res.get("aborted") or "").startswith("world error"):
            return f"{res['aborted']} (see {self.procs.log_dir / 'world-world.log'})"
        if res is not None and res.get("aborted") == "barrier":
            return f"not every node joined within {s.join_timeout:g} s: " + ", ".join(
                self._missing_nodes(res)
            )
        return None

    def _missing_nodes(self, res: dict[str, Any]) -> list[str]:
        nodes = {(n["role"], n["id"]): n for n in res.get("nodes", [])}
        miss = [f"{r} {i}" for (r, i), n in nodes.items() if n.get("pid") is None]
        return miss or ["(see the world's log)"]

    def _graceful_stop(self) -> None:
        """Ask the world to stop (it publishes a result), then give it a moment."""
        if self.session is None:
            return
        with contextlib.suppress(Exception):
            for _ in self.session.get(self.keys.ctl("stop"), timeout=1.0):
                pass
        if self.recorder is not None:
            self.recorder.result_event.wait(3.0)


def _bar_total(s: LaunchSpec) -> int | None:
    """The step bar's length: the step limit (None: --max-steps 0, no limit)."""
    if s.max_steps == 0:
        return None
    return s.max_steps or s.scen.params.max_steps
