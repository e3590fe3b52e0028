"""`endoscan serve`: the console server on the live instrument; `endoscan token`: who may use it.

serve builds the instrument session live (real clock) on the configured instrument (the simulated one by default,
endoscan.session.build_session), hands it to the console server, serves the console's API and web UI under uvicorn,
prints the address to open, and runs until Ctrl-C (or SIGTERM), when a running scan is aborted and archived and the
session ends. It binds to 127.0.0.1 by default and refuses any other address unless tokens are configured (without
them every client is the surgeon "local", which only this machine may be) and TLS is (--tls-cert, --tls-key: the
tokens and commands would otherwise cross the network in clear), or --insecure-no-tls says plain http is meant.

token add / list / remove manage the bearer tokens in the data directory's tokens.json (only hashes are stored;
the token is printed once). A running server picks up changes at once.
"""

from __future__ import annotations

import argparse
import functools
import logging
import signal
import socket
import ssl
from pathlib import Path

from endoscan.cli import CommandError
from endoscan.configuration import load_config
from server.auth_limits import AuthLimits
from server.settings import TlsFiles

DEFAULT_DATA_DIR = Path("endoscan-data")


def add_data_dir_argument(parser: argparse.ArgumentParser) -> None:
    """--data-dir for the commands that act on a server's data directory offline (tokens, the audit log)."""
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=DEFAULT_DATA_DIR,
        help=f"the server's data directory (default: ./{DEFAULT_DATA_DIR})",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    serve = subparsers.add_parser(
        "serve", help="run the console server (REST, WebSockets, web UI) on the live instrument (simulated by default)"
    )
    serve.add_argument("--config", help="instrument configuration (TOML); default: the shipped one")
    serve.add_argument(
        "--data-dir",
        type=Path,
        default=DEFAULT_DATA_DIR,
        help=f"database, tokens, calibrations and scan results (default: ./{DEFAULT_DATA_DIR})",
    )
    serve.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; others need tokens: endoscan token add)",
    )
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any free port)")
    serve.add_argument(
        "--tls-cert", type=Path, help="certificate (PEM) to serve https and wss with (endoscan cert make)"
    )
    serve.add_argument("--tls-key", type=Path, help="the certificate's private key (PEM)")
    serve.add_argument(
        "--insecure-no-tls",
        action="store_true",
        help="serve plain http beyond loopback: tokens and commands cross the network readable by anyone on it",
    )
    limits = AuthLimits()
    serve.add_argument(
        "--auth-failures-max",
        type=int,
        default=limits.failures_max,
        help=f"failed authentications from one address that lock it out (default {limits.failures_max})",
    )
    serve.add_argument(
        "--auth-failure-window-s",
        type=float,
        default=limits.window_s,
        help=f"... within this many seconds (default {limits.window_s:g})",
    )
    serve.add_argument(
        "--auth-lockout-s",
        type=float,
        default=limits.lockout_s,
        help=f"how long the lockout lasts, answered 429 (default {limits.lockout_s:g} s)",
    )
    serve.add_argument(
        "--calibration-dir",
        type=Path,
        help="probe calibrations, loaded at start and saved there (default: DATA_DIR/calibration)",
    )
    viewer = serve.add_mutually_exclusive_group()
    viewer.add_argument(
        "--viewer-port", type=int, default=8080, help="port of the 3D view (viser; default 8080, 0: any free port)"
    )
    viewer.add_argument("--no-viewer", action="store_true", help="do not serve the 3D view")
    serve.add_argument(
        "--snapshot-interval-s",
        type=float,
        default=3.0,
        help="how often a running scan's results are written to disk (default 3 s)",
    )
    serve.set_defaults(handler=_serve)

    token = subparsers.add_parser("token", help="manage the console server's bearer tokens")
    actions = token.add_subparsers(dest="token_action", metavar="ACTION", required=True)
    add = actions.add_parser("add", help="make a token for a user (printed once)")
    add.add_argument("name")
    add.add_argument("--role", required=True, choices=["surgeon", "automation", "observer"])
    add.add_argument("--may-fire", action="store_true", help="an automation token that may fire the laser")
    listing = actions.add_parser("list", help="the users that have tokens")
    remove = actions.add_parser("remove", help="revoke a user's token")
    remove.add_argument("name")
    for parser in (add, listing, remove):
        add_data_dir_argument(parser)
    token.set_defaults(handler=_token)


def _token(args: argparse.Namespace) -> int:
    from server.auth import TokenError, TokenStore
    from server.settings import DataDir

    store = TokenStore(DataDir(args.data_dir).tokens)
    try:
        if args.token_action == "add":
            token = store.add(args.name, args.role, may_fire=args.may_fire)
            print(f"token for {args.name} ({args.role}{', may fire' if args.may_fire else ''}), shown once:")
            print(token)
        elif args.token_action == "remove":
            store.remove(args.name)
            print(f"token of {args.name} removed")
        else:
            for user in store.users():
                print(
                    f"{user['name']:<24} {user['role']:<11} {'may fire' if user['may_fire'] else '':<9} "
                    f"{user['created_utc']}"
                )
    except TokenError as error:
        raise CommandError(str(error)) from None
    return 0


SEND_BUFFER_BYTES = 256 * 1024
"""Kernel send buffer of every client connection (inherited from the listening socket). Left to autotuning it grows
to megabytes for a client that reads slowly, all of it old images queued for that client; bounded, the server's
per-client outbox notices the backlog within a few frames and keeps only the newest. 256 KiB still carries
hundreds of MB/s on a LAN (a buffer per round trip), far more than the streams need."""


def _bind(host: str, port: int) -> socket.socket:
    """The listening socket, bound before the instrument starts so that a busy port fails at once."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as error:
        sock.close()
        raise CommandError(f"cannot listen on {host}:{port}: {error.strerror}") from None
    sock.listen(128)
    return sock


def _tls_files(certificate: Path | None, key: Path | None) -> TlsFiles | None:
    """The TLS files given, checked now (both or neither, readable, the key the certificate's), so that a wrong one
    stops start-up with its name instead of failing every client's handshake."""
    if certificate is None and key is None:
        return None
    if certificate is None or key is None:
        raise CommandError("--tls-cert and --tls-key go together (endoscan cert make --out DIR makes a pair)")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(certificate, key)
    except FileNotFoundError as error:
        raise CommandError(f"TLS: {error.filename}: file not found") from None
    except (ssl.SSLError, OSError) as error:
        raise CommandError(f"TLS: {certificate} with {key}: {error}") from None
    return TlsFiles(certificate, key)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from endoscan.session import SessionError, build_session
    from server.app import create_app
    from server.auth import TokenError, TokenStore
    from server.runtime import ServerRuntime, ServerStartError
    from server.settings import DataDir, ServerSettings, bind_refusal
    from server.store import StoreError

    config = load_config(args.config)
    try:
        tokens_configured = TokenStore(DataDir(args.data_dir).tokens).configured
        auth_limits = AuthLimits(args.auth_failures_max, args.auth_failure_window_s, args.auth_lockout_s)
    except (TokenError, ValueError) as error:
        raise CommandError(str(error)) from None
    tls = _tls_files(args.tls_cert, args.tls_key)
    refusal = bind_refusal(args.host, tokens_configured, tls is not None, args.insecure_no_tls)
    if refusal is not None:
        raise CommandError(f"{refusal} (data directory {args.data_dir})")
    sock = _bind(args.host, args.port)
    port = sock.getsockname()[1]
    settings = ServerSettings(
        data_dir=args.data_dir,
        host=args.host,
        port=port,
        calibration_dir=args.calibration_dir,
        viewer_port=None if args.no_viewer else args.viewer_port,
        snapshot_interval_s=args.snapshot_interval_s,
        tls=tls,
        auth_limits=auth_limits,
    )
    runtime = ServerRuntime(
        settings,
        config,
        functools.partial(build_session, config, realtime=True, calibration_dir=settings.effective_calibration_dir),
    )
    try:
        try:
            runtime.start()
        except (ServerStartError, StoreError, TokenError, SessionError) as error:
            raise CommandError(str(error)) from None
        app = create_app(runtime)
        # No permessage-deflate: it would compress every JPEG once per client on the event loop, for nothing.
        # No access log: a URL could still carry a refused ?token= (answered 400, never written down). No proxy
        # headers: the failed-authentication limit counts the TCP peer, which no header can change.
        server = uvicorn.Server(
            uvicorn.Config(
                app,
                log_level="warning",
                access_log=False,
                proxy_headers=False,
                ws_max_size=1 << 20,
                ws_per_message_deflate=False,
                lifespan="on",
                timeout_graceful_shutdown=5,
                ssl_certfile=None if tls is None else str(tls.certificate),
                ssl_keyfile=None if tls is None else str(tls.key),
            )
        )
        host = f"[{args.host}]" if ":" in args.host else args.host
        auth = "token authentication" if tokens_configured else "no authentication (local loopback)"
        scheme = "http" if tls is None else "https"
        print(f"endoscan console: {scheme}://{host}:{port}/ ({auth}; data in {args.data_dir})", flush=True)
        if runtime.viewer is not None:
            print(f"endoscan 3D view: {runtime.viewer.url}", flush=True)
        # uvicorn shuts down on SIGINT or SIGTERM, then raises the signal again for the handler it found: Ctrl-C then
        # arrives as KeyboardInterrupt, and a service stop (SIGTERM) as ConsoleTerminated instead of ending the
        # process before the instrument is stopped below.
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
        try:
            server.run(sockets=[sock])
        except (KeyboardInterrupt, ConsoleTerminated):
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
    finally:
        runtime.stop()
        sock.close()
        logging.getLogger(__name__).info("console server stopped")
    return 0


class ConsoleTerminated(Exception):
    """SIGTERM (a service stop): shut down as after Ctrl-C."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise ConsoleTerminated()
