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
#: The Foxglove/Lichtblick layout shipped with the view (package data).
LAYOUT = "foxglove-layout.json"
#: The environment variable that may carry the view's token (never argv).
TOKEN_ENV = "ISAPF_VIEW_TOKEN"


def layout_path() -> str:
    """Where the installed Foxglove/Lichtblick layout file is (a 3-D panel on `scene`, plots
    of the CRB and the RMSE, the events)."""
    from importlib import resources

    return str(resources.files("isapf") / "page" / LAYOUT)


def new_token() -> str:
    """A fresh random token for the view (192 bits, URL-safe)."""
    import secrets

    return secrets.token_urlsafe(24)


def write_token(directory: Path) -> Path:
    """A fresh token in `directory`/view-token, owner-only (a secured run's secrets/)."""
    import os

    path = Path(directory) / "view-token"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(new_token() + "\n")
    os.chmod(path, 0o600)
    return path


def read_token(path: str | Path) -> str:
    """A token file's token (its first line); a missing, unreadable or empty file is bad input."""
    from isapf.cmdline import UsageError

    try:
        tok = Path(path).read_text().strip().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"--token-file {path}: {e}") from None
    if not tok or not tok[0].strip() or any(c.isspace() for c in tok[0].strip()):
        raise UsageError(f"--token-file {path}: expected one token on the first line")
    return tok[0].strip()


def view_tls_files(client_config: str | Path) -> tuple[Path, Path]:
    """The certificate and key the view serves wss/https with in a `--secure --tls` run: the
    run's own, from the view's login (its client config file, where `isapf secrets` put them
    inline), as PEM files beside it (owner-only), with the run's CA as `view-ca.pem` for the
    clients to trust; a `view-cert.pem`/`view-key.pem` already there (a certificate made for
    serving) is used as it is."""
    import base64
    import os

    d = Path(client_config).parent
    cert, key, ca = d / "view-cert.pem", d / "view-key.pem", d / "view-ca.pem"
    if cert.exists() and key.exists():
        return cert, key
    tls = json.loads(Path(client_config).read_text())["transport"]["link"]["tls"]
    pem = base64.b64decode(tls["connect_certificate_base64"])
    if not serves_tls(pem):
        raise ValueError(
            f"the certificate of {Path(client_config).name} is not one a server may present "
            f"(no serverAuth): put a server certificate and its key in {cert} and {key}"
        )
    for path, data in (
        (cert, pem),
        (key, base64.b64decode(tls["connect_private_key_base64"])),
        (ca, base64.b64decode(tls["root_ca_certificate_base64"])),
    ):
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    return cert, key


def serves_tls(cert_pem: bytes) -> bool:
    """Whether a certificate may be presented by a TLS server (no extended key usage, or one
    that includes serverAuth): a browser or Foxglove refuses a node's clientAuth-only one."""
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    c = x509.load_pem_x509_certificate(cert_pem)
    try:
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    except x509.ExtensionNotFound:
        return True
    return ExtendedKeyUsageOID.SERVER_AUTH in eku


def _read_tls(cert: str | None, key: str | None) -> tuple[bytes, bytes] | None:
    from isapf.cmdline import UsageError

    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise UsageError("--tls-cert and --tls-key go together")
    out = []
    for flag, path in (("--tls-cert", cert), ("--tls-key", key)):
        try:
            data = Path(path).read_bytes()
        except OSError as e:
            raise UsageError(f"{flag} {path}: {e}") from None
        if b"-----BEGIN" not in data:
            raise UsageError(f"{flag} {path}: not a PEM file")
        out.append(data)
    return out[0], out[1]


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
    token: str | None = None,
    tls: tuple[bytes, bytes] | None = None,
) -> int:
    """Serve a swarm (`connect`) or a recording (`recording`) until `stop` (or a signal).

    With `token`, the page and the WebSocket refuse a request without it; with `tls` (PEM
    certificate and key), both are served over TLS (https, wss)."""
    import ssl

    from isapf.cmdline import UsageError
    from isapf.view_ws import server_ssl_context
    from isapf.viewer import SUBPROTOCOLS, FoxgloveServer, LiveState, Mailbox, Pump, SwarmFeed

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
        page_ssl = server_ssl_context(*tls) if tls is not None else None
    except (ssl.SSLError, OSError) as e:
        if session is not None:
            session.close()
        raise UsageError(f"--tls-cert/--tls-key: {e}") from None
    try:
        fx = FoxgloveServer(
            host=host,
            port=port,
            name=f"isapf {swarm}",
            ctl=feed.ctl if feed is not None else None,
            control=control and feed is not None,
            token=token,
            tls=tls,
        )
    except (RuntimeError, OSError) as e:  # a port in use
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
            "subprotocols": list(SUBPROTOCOLS),
            "tls": tls is not None,
            "token": token,
            "swarm": swarm,
            "control": bool(control and feed is not None),
            "source": "recording" if recording is not None else "swarm",
        }
        kw: dict[str, Any] = {"token": token, "ssl_context": page_ssl}
        try:
            pages = PageServer(host, page_port_for(port, page_port), cfg, **kw).start()
        except OSError as e:
            if page_port is not None:
                fx.stop()
                raise UsageError(f"--page-port {page_port}: {e}") from None
            pages = PageServer(host, 0, cfg, **kw).start()  # PORT + 1 is taken: any free one
    where = f"page {page_url(host, pages.port, token, tls is not None)}" if pages else "no page"
    ro = "" if control and feed is not None else ", read-only"
    print(
        f"isapf view: swarm {swarm}: Foxglove {fx.url(host)} ({' or '.join(SUBPROTOCOLS)}"
        f"{ro}), {where}\nisapf view: Foxglove/Lichtblick layout: {layout_path()}",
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


def page_url(host: str, port: int, token: str | None, tls: bool) -> str:
    """The page's URL, with the token when there is one."""
    from urllib.parse import quote

    tok = f"?token={quote(token)}" if token else ""
    return f"{'https' if tls else 'http'}://{host}:{port}/{tok}"


def view_token(args: argparse.Namespace) -> str | None:
    """The view's token: --token-file's, else $ISAPF_VIEW_TOKEN, else a fresh one when the
    view logs in (a secured swarm: its page and WebSocket are not left open), else none."""
    import os

    if getattr(args, "token_file", None):
        return read_token(args.token_file)
    env_tok = os.environ.get(TOKEN_ENV, "").strip()
    if env_tok:
        return env_tok
    if getattr(args, "zenoh_config", None) or getattr(args, "user", None):
        return new_token()
    return None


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
        token=view_token(args),
        tls=_read_tls(args.tls_cert, args.tls_key),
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
    g.add_argument(
        "--token-file",
        metavar="FILE",
        help="the token the page and the WebSocket ask for (?token=... in their URLs): the "
        f"first line of FILE (a secured run's secrets/view-token), else ${TOKEN_ENV}; a view "
        "that logs in (--zenoh-config, --user) makes a fresh one; otherwise none",
    )
    g.add_argument(
        "--tls-cert",
        metavar="PEM",
        help="serve wss:// and https:// with this certificate (with --tls-key); "
        "`isapf run --secure --tls --view` uses the run's own",
    )
    g.add_argument("--tls-key", metavar="PEM", help="the private key of --tls-cert (PKCS#8 PEM)")


def add_parser(sub: Any) -> None:
    from isapf import options
    from isapf.cmdline import HelpFormatter

    p = sub.add_parser(
        "view",
        help="watch a running swarm live (Foxglove WebSocket and a page of its own)",
        description="An observer node: joins a swarm read-only and serves the Foxglove "
        "WebSocket protocol (subprotocol foxglove.sdk.v1 or foxglove.websocket.v1, so "
        "Foxglove, Lichtblick and older Foxglove Studio connect) with the recording's topics, "
        "schemas and 3-D scene, and a page of its own on the next port. Open Foxglove or "
        "Lichtblick, 'Open connection', the ws:// URL it prints, and import the layout file it "
        "names; or the page in a browser. Read-only unless --control. It drops frames rather "
        "than queue them: a slow or vanished viewer costs the swarm nothing (SECURITY.md, "
        "'The view').",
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


def add_view_flag(p: argparse.ArgumentParser, what: str, *, control: bool = False) -> None:
    """`--view [PORT]` (and with `control`, the run's `--control` for its view)."""
    p.add_argument(
        "--view",
        type=_port,
        nargs="?",
        const=DEFAULT_PORT,
        metavar="PORT",
        help=f"{what}: Foxglove WebSocket on PORT (default {DEFAULT_PORT} "
        "when given without one), the page on PORT + 1 (isapf view --help)",
    )
    if control:
        p.add_argument(
            "--control",
            action="store_true",
            help="with --view: the view offers pause/resume/stop (Foxglove services, page "
            "buttons); without it the view is read-only, secured or not (SECURITY.md)",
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
        token=view_token(args),
        tls=_read_tls(args.tls_cert, args.tls_key),
    )


def view_argv(
    port: int,
    *,
    control: bool = False,
    token_file: Path | None = None,
    tls: tuple[Path, Path] | None = None,
) -> list[str]:
    """The launcher's extra flags for its view child (`isapf run --view PORT`): read-only
    unless `control`; a secured run's token file and, with --tls, its certificate."""
    argv = ["--port", str(port), *(["--control"] if control else [])]
    if token_file is not None:
        argv += ["--token-file", str(token_file)]
    if tls is not None:
        argv += ["--tls-cert", str(tls[0]), "--tls-key", str(tls[1])]
    return argv
