"""`isapf run --engine processes`: a whole swarm of OS processes on one machine.

Starts the embedded router (or joins one), opens its own session to record everything, then
starts the world, one process per anchor and one per agent; shows progress; writes the run
directory; and stops every process it started: at the end, on Ctrl-C, and when the world or
the router dies. Children also die with the launcher (PR_SET_PDEATHSIG), so none is orphaned.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from isapf.options import BY_NAME, argv_for
from isapf.params import Options
from isapf.protocol import Keys
from isapf.scenario import Scenario
from isapf.spawner import ROLES as FORKED_ROLES
from isapf.spawner import Forked, Spawner

log = logging.getLogger("isapf.launcher")


class LaunchError(RuntimeError):
    """The swarm could not run (a node missing, the world or router died)."""


@dataclass
class Child:
    role: str
    id: str
    argv: list[str]
    env: dict[str, str]
    log_path: Path
    popen: subprocess.Popen[bytes] | Forked | None = None
    restarts: int = 0
    expected_exit: bool = False
    stopped: bool = False  # SIGSTOPped by a fault

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None


@dataclass
class ProcessGroup:
    """The processes a launcher started, with their logs; stops them all on the way out."""

    log_dir: Path
    children: dict[tuple[str, str], Child] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    #: forks agents and anchors from one template process (isapf/spawner.py); None: exec
    spawner: Spawner | None = None
    spawner_pid: int | None = None

    def start_spawner(self) -> None:
        """Start the template process (it imports the node code while the router starts);
        ISAPF_SPAWN=exec starts every node with its own `python -m <role>` instead."""
        if os.environ.get("ISAPF_SPAWN") == "exec":
            return
        e = dict(os.environ)
        e["ISAPF_PARENT_PID"] = str(os.getpid())
        e.setdefault("PYTHONUNBUFFERED", "1")
        self.spawner = Spawner(self.log_dir / "spawner.log", e)
        self.spawner_pid = self.spawner.proc.pid

    def start(
        self, role: str, node_id: str, argv: list[str], env: dict[str, str] | None = None
    ) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        e = dict(os.environ)
        e["ISAPF_PARENT_PID"] = str(os.getpid())
        e.setdefault("PYTHONUNBUFFERED", "1")
        if role == "world":
            # its one big BLAS call (the network CRB of the record, never fed back to the
            # agents) is 15x slower on 2 threads when the cores are busy: OpenBLAS's threads
            # spin while the swarm's processes wait for a core (BENCHMARKS.md)
            e.setdefault("OPENBLAS_NUM_THREADS", "1")
            # a loaded launcher may take seconds to ask for the result; it stops the world
            # as soon as it has it
            e.setdefault("ISAPF_RESULT_LINGER", "10")
        if env:
            e.update(env)
        key = (role, node_id)
        child = self.children.get(key) or Child(
            role, node_id, argv, e, self.log_dir / f"{role}-{node_id}.log"
        )
        child.argv, child.env = argv, e
        sp = self.spawner
        if sp is not None and role in FORKED_ROLES and argv[1:3] == ["-m", role] and sp.alive():
            child.popen = sp.spawn(role, argv[3:], e, child.log_path, name=node_id)
        else:
            logf = open(child.log_path, "ab")  # noqa: SIM115 - handed to the child
            child.popen = subprocess.Popen(
                argv,
                env=e,
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
            logf.close()
        child.expected_exit = False
        child.stopped = False
        self.children[key] = child
        self.history.append({"role": role, "id": node_id, "pid": child.pid, "t": time.time()})
        return child

    def get(self, role: str, node_id: str) -> Child:
        try:
            return self.children[(role, node_id)]
        except KeyError:
            raise LaunchError(f"no {role} {node_id!r} was started by this launcher") from None

    def restart(self, role: str, node_id: str) -> Child:
        c = self.get(role, node_id)
        if c.alive():
            self.terminate(c)
        c.restarts += 1
        return self.start(role, node_id, c.argv, None)

    def kill(self, c: Child, sig: int = signal.SIGKILL) -> None:
        if c.popen is not None and c.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(c.popen.pid, sig)

    def terminate(self, c: Child, timeout: float = 5.0) -> None:
        c.expected_exit = True
        if c.popen is None or c.popen.poll() is not None:
            return
        if c.stopped:
            self.kill(c, signal.SIGCONT)
        self.kill(c, signal.SIGTERM)
        try:
            c.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill(c, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(2.0)

    def exited(self) -> list[Child]:
        """Children that exited without being asked to."""
        out = []
        for c in self.children.values():
            if c.popen is not None and c.popen.poll() is not None and not c.expected_exit:
                c.expected_exit = True  # report once
                out.append(c)
        return out

    def stop_all(
        self, timeout: float = 5.0, order: tuple[str, ...] = ("agent", "anchor", "world", "router")
    ) -> None:
        """SIGTERM everything (router last), then SIGKILL what is left after `timeout`."""
        by_role = {r: [c for c in self.children.values() if c.role == r] for r in order}
        others = [c for c in self.children.values() if c.role not in order]
        for group in [*(by_role[r] for r in order), others]:
            for c in group:
                c.expected_exit = True
                if c.alive():
                    if c.stopped:
                        self.kill(c, signal.SIGCONT)
                    self.kill(c, signal.SIGTERM)
            deadline = time.monotonic() + timeout
            for c in group:
                if c.popen is None:
                    continue
                try:
                    c.popen.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s %s did not stop on SIGTERM: killing it", c.role, c.id)
                    self.kill(c)
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        c.popen.wait(2.0)
        if self.spawner is not None and all(
            not c.alive() for c in self.children.values() if isinstance(c.popen, Forked)
        ):
            self.spawner.close()
            self.spawner = None


class FaultExecutor:
    """Executes the process and router faults the world announces (kill, stop, restart,
    router_restart) on the processes this launcher owns, and acknowledges each to the world,
    which holds the step until then so that a fault lands on its step.

    Lockstep: a kill's restart and a stop's SIGCONT wait for the world's `fault_end` (at the
    fault's end step, which the world holds until the node is back); realtime: they are
    timed in seconds."""

    def __init__(self, launcher: Launcher) -> None:
        self.l = launcher
        self.applied: list[dict[str, Any]] = []
        self._ends: dict[str, Any] = {}  # fault id -> what ends it (lockstep)
        self._lock = threading.Lock()

    @property
    def lockstep(self) -> bool:
        return self.l.spec.mode != "realtime"

    def role_of(self, node: str) -> str:
        scen = self.l.spec.scen
        if node in scen.agent_ids:
            return "agent"
        if node in scen.anchor_ids:
            return "anchor"
        raise LaunchError(f"fault target {node!r} is not a node of the scenario")

    def on_event(self, m: dict[str, Any]) -> None:
        if m["kind"] == "fault_end":
            self._on_end(m)
            return
        if m["kind"] != "fault_start":
            return
        d = m.get("detail") or {}
        kind = d.get("kind")
        if kind not in ("kill", "stop", "restart", "router_restart"):
            return
        from isapf.zsession import fault_confirmed

        if not fault_confirmed(self.l.session, self.l.keys, str(d.get("id")), kind, d.get("node")):
            log.warning("fault %s (%s): the world did not confirm it: ignored", d.get("id"), kind)
            return
        ok, err = True, None
        if kind == "router_restart":
            # acknowledge first: once the router is down the world could not hear us
            self.ack(d.get("id", "?"), True, None)
        try:
            self.execute(d)
        except Exception as e:  # report, never crash the launcher
            ok, err = False, str(e)
            log.warning("fault %s (%s) failed: %s", d.get("id"), kind, e)
        self.applied.append(
            {
                "id": d.get("id"),
                "kind": kind,
                "node": d.get("node"),
                "step": m["step"],
                "t": time.time(),
                "ok": ok,
                "error": err,
            }
        )
        if kind != "router_restart":
            self.ack(d.get("id", "?"), ok, err)

    def _on_end(self, m: dict[str, Any]) -> None:
        """Lockstep: the world ended a fault at its end step: restart / continue the node (in
        a thread: the recorder's callback must not wait for a process to start)."""
        d = m.get("detail") or {}
        fid = str(d.get("id"))
        with self._lock:
            end = self._ends.pop(fid, None)
        if end is None:
            return
        kind, node, fn = end

        def run() -> None:
            from isapf.zsession import fault_confirmed

            if not fault_confirmed(self.l.session, self.l.keys, fid, kind, node, ended=True):
                log.warning("fault %s (%s): the world did not confirm its end: ignored", fid, kind)
                with self._lock:
                    self._ends[fid] = end  # a forged end: the real one is still to come
                return
            try:
                fn()
            except Exception as e:  # report, never crash the launcher
                log.warning("fault %s (%s): ending it failed: %s", fid, kind, e)

        threading.Thread(target=run, daemon=True, name=f"fault-end-{fid}").start()

    def _at_end(self, d: dict[str, Any], delay: float | None, fn: Any, *args: Any) -> None:
        """Run fn(*args) when the fault ends: at the world's fault_end (lockstep), after
        `delay` s (realtime; None: never)."""
        if self.lockstep:
            with self._lock:
                self._ends[str(d.get("id"))] = (d["kind"], d.get("node"), lambda: fn(*args))
        elif delay is not None:
            self._later(float(delay), fn, *args)

    def ack(self, fid: str, ok: bool, err: str | None) -> None:
        import json

        sess = self.l.session
        if sess is None:
            return
        body = json.dumps({"id": fid, "ok": ok, "error": err}).encode()
        for _ in range(20):
            with contextlib.suppress(Exception):
                if list(sess.get(self.l.keys.ctl("fault_ack"), payload=body, timeout=1.0)):
                    return
            time.sleep(0.1)

    def _later(self, delay: float, fn: Any, *args: Any) -> None:
        t = threading.Timer(delay, fn, args)
        t.daemon = True
        t.start()

    def execute(self, d: dict[str, Any]) -> None:
        kind, dur = d["kind"], d.get("duration")
        node = str(d.get("node") or "")
        procs = self.l.procs
        if kind == "router_restart":
            r = procs.get("router", "router")
            r.expected_exit = True
            procs.kill(r, signal.SIGKILL)
            if r.popen is not None:
                r.popen.wait(5)
            down = float(d.get("down_s", 1.0))
            self._later(down, procs.restart, "router", "router")
            return
        role = self.role_of(node)
        c = procs.get(role, node)
        if kind == "kill":
            c.expected_exit = True
            procs.kill(c, signal.SIGKILL)
            if c.popen is not None:
                c.popen.wait(5)
            back = d.get("restart_after", dur)  # restart_after, else duration; None = stays dead
            if back is not None:
                self._at_end(d, back, procs.restart, role, node)
        elif kind == "stop":
            procs.kill(c, signal.SIGSTOP)
            c.stopped = True

            def cont() -> None:
                procs.kill(c, signal.SIGCONT)
                c.stopped = False

            self._at_end(d, dur if dur is not None else 3.0, cont)
        elif kind == "restart":
            procs.restart(role, node)


def node_argv(role: str, *args: str) -> list[str]:
    """Command line of a node process (`python -m <role> ...`; the router's is
    `python -m isapf.nodes_cli router ...`)."""
    if role == "router":
        return [sys.executable, "-m", "isapf.nodes_cli", "router", *args]
    return [sys.executable, "-m", role, *args]


@dataclass
class LaunchSpec:
    """Everything `isapf run --engine processes` needs."""

    scen: Scenario
    scenario_arg: str
    opts: Options
    seed: int
    z_is: float
    out: Path
    mode: str = "lockstep"
    rate: float = 10.0
    listen: str | None = None
    connect: str | None = None
    swarm: str | None = None
    join_timeout: float = BY_NAME["join_timeout"].default
    step_timeout: float = BY_NAME["step_timeout"].default
    lease_ms: int = BY_NAME["lease_ms"].default
    faults_file: str | None = None
    progress: bool = True
    rmse_samples: int = 100
    log_level: str = BY_NAME["log_level"].default_for("run")
    max_steps: int | None = None
    timeout: float | None = None
    restart: str = "never"
    view: int | None = None  # serve the run live on this port (`isapf view` beside it)
    secure: bool = False
    tls: bool = False

    def values(self) -> dict[str, Any]:
        """The table's option values of this run (isapf/options.py): what the nodes get."""
        return {
            **self.opts.to_dict(),
            "seed": self.seed,
            "z_is": self.z_is,
            "mode": self.mode,
            "rate": self.rate,
            "max_steps": self.max_steps,
            "join_timeout": self.join_timeout,
            "step_timeout": self.step_timeout,
            "lease_ms": self.lease_ms,
            "faults": self.faults_file,
            "log_level": self.log_level,
        }


class Launcher:
    def __init__(self, spec: LaunchSpec) -> None:
        self.spec = spec
        self.swarm = spec.swarm or f"run-{uuid.uuid4().hex[:8]}"
        self.keys = Keys(self.swarm)
        self.procs = ProcessGroup(Path(spec.out) / "logs")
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

            self.secrets = generate(
                Path(self.spec.out) / "secrets", self.spec.scen, self.swarm, tls=self.spec.tls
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

    def open_session(self) -> None:
        from isapf.recorder import Recorder
        from isapf.rundir import meta
        from isapf.zsession import client_config, connect_session

        cfg = client_config(
            [self.endpoint], lease_ms=self.spec.lease_ms, config_file=self._creds("recorder")
        )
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
        from isapf.router import count_denials

        return {
            "acl": "default-deny",
            "auth": "user/password",
            "tls": self.spec.tls,
            "secrets": "secrets/",
            "acl_denied": count_denials(self.procs.log_dir / "router-router.log"),
        }

    def start_view(self, common: list[str], port: int) -> None:
        """`isapf run --view PORT`: an observer process beside the run (it may die: the run
        goes on without it)."""
        from isapf.view_cli import page_port_for, view_argv

        argv = [sys.executable, "-m", "isapf.cli", "view", *common, *view_argv(port)]
        self.procs.start("view", "view", argv)
        page = page_port_for(port, None)
        print(
            f"isapf: view: Foxglove ws://127.0.0.1:{port}, page http://127.0.0.1:{page}/",
            file=sys.stderr,
            flush=True,
        )

    # -- progress ----------------------------------------------------------------------------
    def _on_message(self, key: str, m: dict[str, Any]) -> None:
        t = m["type"]
        if t == "hello" and m["role"] in ("agent", "anchor"):
            self._joined.add((m["role"], m["id"]))
        if t == "event":
            if m["kind"] == "started" and self._started_at is None:
                self._started_at = time.monotonic()
            self.faults.on_event(m)
        if t == "report":
            n_wp = self._n_wp.get(m["id"], 0)
            self._agent_wp[m["id"]] = "done" if m["done"] else f"{m['wp']}/{n_wp}"
        elif t == "truth" and self._progress is not None:
            now = time.monotonic()
            if now - self._last_bar < self._bar_interval:
                return
            self._last_bar = now
            if len(self._n_wp) <= 6:
                wp = " ".join(f"{k}:{v}" for k, v in sorted(self._agent_wp.items()))
            else:  # a swarm: how many are done, not each one
                done = sum(v == "done" for v in self._agent_wp.values())
                wp = f"{done}/{len(self._n_wp)} done"
            self._progress.set_postfix_str(f"crb {m['crb']:.2f} m  wp {wp}", refresh=False)
            self._progress.update(m["step"] - self._progress.n)
        elif t == "event" and m["kind"] in (
            "node_lost",
            "node_recovered",
            "missed_step",
            "barrier_timeout",
            "fault_start",
            "fault_end",
        ):
            d = m.get("detail") or {}
            what = f" ({d['kind']} {d.get('id', '')})" if m["kind"].startswith("fault") else ""
            msg = f"isapf: step {m['step']}: {m['kind']}{what} {m.get('node', '')}".rstrip()
            if self._progress is not None:
                self._progress.write(msg, file=sys.stderr)
            else:
                print(msg, file=sys.stderr)

    def _say(self, msg: str) -> None:
        if self._progress is not None:
            self._progress.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr, flush=True)

    def _join_progress(self, t0: float) -> None:
        """`joined 87/109 (missing: ...)` while the swarm starts (every second on a terminal,
        every 5 s in a log), then the start-up time once the world has started the mission."""
        if self.startup_s is not None or not self.spec.progress:
            return
        scen = self.spec.scen
        total = len(scen.agents) + len(scen.anchors)
        now = time.monotonic()
        if self._started_at is not None:
            self.startup_s = self._started_at - t0
            if self._progress is not None:  # its rate: steps of the mission, not of start-up
                self._progress.reset(total=self._progress.total)
            self._say(f"isapf: joined {total}/{total}: mission started at {self.startup_s:.1f} s")
            return
        n = len(self._joined & self._node_keys)
        last_t, last_n = self._join_shown
        if now - last_t < (1.0 if sys.stderr.isatty() else 5.0) or n in (last_n, total):
            return  # (all joined: the mission's start says so)
        self._join_shown = (now, n)
        missing = [i for r, i in sorted(self._node_keys - self._joined)]
        more = f" +{len(missing) - 6} more" if len(missing) > 6 else ""
        self._say(
            f"isapf: joined {n}/{total} after {now - t0:.1f} s"
            + (f" (missing: {', '.join(missing[:6])}{more})" if missing else "")
        )

    @property
    def _node_keys(self) -> set[tuple[str, str]]:
        scen = self.spec.scen
        return {("agent", a) for a in scen.agent_ids} | {("anchor", a) for a in scen.anchor_ids}

    # -- running ---------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from isapf.recorder import finish_run

        s = self.spec
        Path(s.out).mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        interrupted = False
        error: str | None = None
        old_term = signal.getsignal(signal.SIGTERM)

        def on_term(_sig: int, _frm: Any) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, on_term)
        try:
            self.procs.start_spawner()  # it imports the node code while the router starts
            self.start_router()
            self.open_session()
            self.start_nodes()
            if s.progress:
                from tqdm import tqdm

                self._progress = tqdm(
                    total=(s.max_steps or s.scen.params.max_steps),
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
        while not rec.result_event.wait(0.1):
            self._join_progress(t0)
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


def step_rate_line(s: dict[str, Any]) -> str:
    """`isapf: 200 steps at 23.1 steps/s (lockstep), 0 missed steps; start-up 9.8 s`."""
    rate = s.get("steps_per_s")
    ev = s.get("events") or {}
    miss = ev.get("missed_step", 0)
    what = "missed ticks" if s.get("mode") == "realtime" else "missed steps"
    up = s.get("startup_s")
    return (
        f"isapf: {s.get('steps')} steps"
        + (f" at {rate:.1f} steps/s" if rate else "")
        + f" ({s.get('mode')}), {miss} {what}"
        + (f"; start-up {up:.1f} s" if up is not None else "")
    )
