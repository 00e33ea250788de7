"""`isapf view`: watch a running swarm live in Foxglove (WebSocket) or in the view's own page;
and the `--view` flags of `isapf run` and `isapf replay`."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from isapf.zsession import add_connection_args, connect_list, env, setup_logging

#: Foxglove's usual WebSocket port; the page is served on the next one.
DEFAULT_PORT = 8765


def page_port_for(port: int, page_port: int | None) -> int:
    """The page's HTTP port: as given, else the WebSocket port + 1 (any free one for port 0)."""
    if page_port is not None:
        return page_port
    return port + 1 if port else 0


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v}: a port is 0..65535 (0 = any free one)")
    return v


def serve(
    *,
    host: str,
    port: int,
    page_port: int | None,
    page: bool = True,
    control: bool = False,
    links: bool = True,
    max_rate: float = 30.0,
    swarm: str,
    connect: list[str] | None = None,
    session_kw: dict[str, Any] | None = None,
    join_timeout: float = 60.0,
    recording: Path | None = None,
    speed: float = 1.0,
    stop: threading.Event | None = None,
) -> int:
    """Serve a swarm (`connect`) or a recording (`recording`) until `stop` (or a signal)."""
    from isapf.cmdline import UsageError
    from isapf.viewer import SUBPROTOCOL, FoxgloveServer, LiveState, Mailbox, Pump, SwarmFeed

    if not 0.1 <= max_rate <= 1000:
        raise UsageError(f"--max-rate {max_rate:g}: expected 0.1 .. 1000 rounds per second")
    stop = stop or threading.Event()
    box = Mailbox()
    state = LiveState(swarm)
    feed: SwarmFeed | None = None
    session: Any = None
    if recording is None:
        from isapf.zsession import client_config, connect_session

        eps = connect or ["tcp/127.0.0.1:7447"]
        session = connect_session(client_config(eps, **(session_kw or {})), eps, join_timeout)
        feed = SwarmFeed(session, swarm, box, links=links)
    else:
        from isapf.record import read_attachment

        raw = read_attachment(recording)
        if raw:
            with contextlib.suppress(ValueError):
                scen = json.loads(raw)
                if isinstance(scen, dict) and "agents" in scen:
                    state.set_scenario(scen)
    try:
        fx = FoxgloveServer(
            host=host,
            port=port,
            name=f"isapf {swarm}",
            ctl=feed.ctl if feed is not None else None,
            control=control and feed is not None,
        )
    except RuntimeError as e:  # the SDK's error for a port in use
        if session is not None:
            session.close()
        raise UsageError(f"--port {port}: {e}") from None
    pump = Pump(box, state, fx, max_rate=max_rate)
    if feed is not None:
        pump.config_source = feed.scenario
    pump.start()
    pages = None
    if page:
        from isapf.viewpage import PageServer

        cfg = {
            "ws_port": fx.port,
            "subprotocol": SUBPROTOCOL,
            "swarm": swarm,
            "control": bool(control and feed is not None),
            "source": "recording" if recording is not None else "swarm",
        }
        try:
            pages = PageServer(host, page_port_for(port, page_port), cfg).start()
        except OSError as e:
            if page_port is not None:
                fx.stop()
                raise UsageError(f"--page-port {page_port}: {e}") from None
            pages = PageServer(host, 0, cfg).start()  # PORT + 1 is taken: any free one
    where = f"page http://{host}:{pages.port}/" if pages is not None else "no page"
    print(
        f"isapf view: swarm {swarm}: Foxglove ws://{host}:{fx.port} ({SUBPROTOCOL}), {where}",
        file=sys.stderr,
        flush=True,
    )
    reader: threading.Thread | None = None
    if recording is not None:
        from isapf.viewer import feed_recording

        def read() -> None:
            n = feed_recording(recording, box, speed=speed, stop=stop, swarm=swarm)
            print(f"isapf view: recording served ({n} messages)", file=sys.stderr, flush=True)

        reader = threading.Thread(target=read, name="view-recording", daemon=True)
        reader.start()
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        pump.join()
        dropped = sum(box.dropped.values())
        print(
            f"isapf view: {box.received} messages received, {dropped} dropped for newer ones, "
            f"{state.rejects.total} malformed, {fx.sent} sent",
            file=sys.stderr,
            flush=True,
        )
        if pages is not None:
            pages.stop()
        if feed is not None:
            feed.close()
        fx.stop()
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
    return 0


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(_sig: int, _frm: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def cmd_view(args: argparse.Namespace) -> int:
    from isapf import options
    from isapf.runfind import apply_run
    from isapf.zsession import die_with_parent

    apply_run(args)  # --run DIR: the run's endpoint and swarm
    options.resolve(args, "view")
    die_with_parent()
    setup_logging(args.log_level, "view", "view")
    return serve(
        host=args.host,
        port=args.port,
        page_port=args.page_port,
        page=not args.no_page,
        control=args.control,
        links=not args.no_links,
        max_rate=args.max_rate,
        swarm=args.swarm,
        connect=connect_list(args),
        session_kw={
            "lease_ms": args.lease_ms,
            "user": args.user,
            "password": args.password,
            "config_file": args.zenoh_config,
        },
        join_timeout=args.join_timeout,
        stop=_stop_on_signals(),
    )


def add_serving_args(p: argparse.ArgumentParser) -> None:
    """Where and how the view serves (shared by `isapf view` and `isapf replay --view`)."""
    g = p.add_argument_group("view")
    g.add_argument(
        "--host",
        default=env("view_host", "127.0.0.1"),
        help="address to serve on (env ISAPF_VIEW_HOST; 0.0.0.0 = every interface)",
    )
    g.add_argument(
        "--page-port",
        type=_port,
        help="HTTP port of the page (default: the WebSocket port + 1)",
    )
    g.add_argument("--no-page", action="store_true", help="serve the Foxglove WebSocket only")
    g.add_argument(
        "--max-rate",
        type=float,
        default=30.0,
        help="publishing rounds per second; in between, only the newest message of each "
        "topic is kept (older ones are dropped, never queued)",
    )


def add_parser(sub: Any) -> None:
    from isapf import options
    from isapf.cmdline import HelpFormatter

    p = sub.add_parser(
        "view",
        help="watch a running swarm live (Foxglove WebSocket and a page of its own)",
        description="An observer node: joins a swarm read-only and serves the Foxglove "
        "WebSocket protocol (subprotocol foxglove.sdk.v1) with the recording's topics, schemas "
        "and 3-D scene, and a page of its own on the next port. Open Foxglove, 'Open "
        "connection', ws://HOST:PORT; or the page in a browser. It drops frames rather than "
        "queue them: a slow or vanished viewer costs the swarm nothing.",
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--port",
        type=_port,
        default=int(env("view_port", str(DEFAULT_PORT)) or DEFAULT_PORT),
        help="WebSocket port (env ISAPF_VIEW_PORT; 0 = any free one)",
    )
    p.add_argument(
        "--control",
        action="store_true",
        help="offer pause/resume/stop (the world's ctl/* queryables) as Foxglove services and "
        "page buttons; without it the view is read-only (status only)",
    )
    p.add_argument(
        "--no-links",
        action="store_true",
        help="do not subscribe to the agents' observations (no radio links in the scene)",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=float(env("join_timeout", "5") or 5),
        help="seconds to wait for the router: with none there, the view says so and exits 3 "
        "(env ISAPF_JOIN_TIMEOUT)",
    )
    add_serving_args(p)
    add_connection_args(p)
    from isapf.runfind import add_run_arg

    add_run_arg(p)
    options.add_args(p, "view")
    p.set_defaults(func=cmd_view)


# -- the --view flags of run and replay --------------------------------------------------------


def add_view_flag(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--view",
        type=_port,
        nargs="?",
        const=DEFAULT_PORT,
        metavar="PORT",
        help=f"{what}: Foxglove WebSocket on PORT (default {DEFAULT_PORT} "
        "when given without one), the page on PORT + 1 (isapf view --help)",
    )


def replay_view(args: argparse.Namespace) -> int:
    """`isapf replay DIR --view [PORT]`: serve the recording instead of publishing it."""
    from isapf.record import find_mcap

    try:
        mcap = find_mcap(args.dir)
    except FileNotFoundError as e:
        from isapf.cmdline import UsageError

        raise UsageError(str(e)) from None
    setup_logging(args.log_level, "view", "replay")
    return serve(
        host=args.host,
        port=args.view,
        page_port=args.page_port,
        page=not args.no_page,
        max_rate=args.max_rate,
        swarm=args.swarm or "replay",
        recording=mcap,
        speed=args.speed,
        stop=_stop_on_signals(),
    )


def view_argv(port: int, *, control: bool = True) -> list[str]:
    """The launcher's extra flags for its view child (`isapf run --view PORT`)."""
    return ["--port", str(port), *(["--control"] if control else [])]
