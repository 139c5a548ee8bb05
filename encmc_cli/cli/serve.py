"""``encmc serve controller`` and ``encmc serve memory``: the roles as long-running network services."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from encmc_cli.cli.app import app
from encmc_cli.cli.render import reports_errors
from encmc_cli.config import default

serve_app = typer.Typer(help="Run the controller side or the memory as a network service (CURVE-authenticated).",
                        no_args_is_help=True)
app.add_typer(serve_app, name="serve", short_help="Run the controller side or the memory as a service.")

LISTEN_HELP = "Address to listen on, tcp://HOST:PORT (port 0: one the system chooses, named in the first line)."
IdentityOption = typer.Option(..., "--identity", help="This service's transport key pair NAME.zkey (from "
                              "'encmc keygen --transport'; mode 0600).")
AllowOption = typer.Option([], "--allow", help="A client's public transport key CLIENT.zpub (repeatable); "
                           "without it, any client that knows this service's public key (loopback only).")
FreshBitsOption = typer.Option(default("net.max_fresh_bits"), "--max-fresh-bits", min=64, max=16384,
                               help="Largest fresh group (a key of no RFC 7919 group, e.g. keygen --bits 128) a "
                               "client may send: each is verified by Miller-Rabin once, in a worker process (seconds "
                               "beyond a few thousand bits, while other clients are answered).")
IdleOption = typer.Option(default("net.idle_timeout"), "--idle-timeout", min=0.1,
                          help="Drop a session idle this many seconds.")


def _log(line: str) -> None:
    print(f"encmc: {line}", file=sys.stderr, flush=True)


@serve_app.command("controller", short_help="The controller side: Enc(Φ) ⊗ Enc(ξ), no key.")
@reports_errors
def serve_controller(
    listen: str = typer.Option("tcp://127.0.0.1:7301", "--listen", help=LISTEN_HELP),
    identity: Path = IdentityOption,
    allow: list[Path] = AllowOption,
    max_sessions: int = typer.Option(default("net.max_sessions"), "--max-sessions", min=1, max=4096,
                                     help="Sessions held at once."),
    idle_timeout: float = IdleOption,
    max_fresh_bits: int = FreshBitsOption,
) -> None:
    """The controller side: Enc(Φ) ⊗ Enc(ξ) for plant sides that connect; never sees a key of the scheme."""
    from encmc_cli.net.controller_service import MAX_FRAME, ControllerService

    server = _server(listen, identity, allow, MAX_FRAME)
    service = ControllerService(server, max_sessions=max_sessions, idle_timeout=idle_timeout, log=_log,
                                fresh_bits=max_fresh_bits)
    _run(service, server, f"controller side listening on {server.endpoint}")


@serve_app.command("memory", short_help="The motion memory: stores, lists and scales archives.")
@reports_errors
def serve_memory(
    listen: str = typer.Option("tcp://127.0.0.1:7302", "--listen", help=LISTEN_HELP),
    root: Path = typer.Option(..., "--root", help="Folder of the stored archives."),
    identity: Path = IdentityOption,
    allow: list[Path] = AllowOption,
    idle_timeout: float = IdleOption,
    max_fresh_bits: int = FreshBitsOption,
    admin: list[Path] = typer.Option([], "--admin", help="A client's public transport key CLIENT.zpub that may "
                                     "replace or scale in place any archive (repeatable); every other client only "
                                     "the archives it stored."),
) -> None:
    """The secure motion memory: stores, lists, streams and scales archives; never sees a secret key."""
    from encmc_cli.net.memory_service import MAX_FRAME, MemoryService

    if not root.is_dir():
        from encmc_cli.errors import EncmcError

        raise EncmcError(f"--root {root} is not a folder", "create it first")
    from encmc_cli.net.transport import load_public

    admins = [load_public(path) for path in admin]
    server = _server(listen, identity, allow, MAX_FRAME)
    try:
        service = MemoryService(server, root, idle_timeout=idle_timeout, log=_log, fresh_bits=max_fresh_bits,
                                admins=admins)
    except BaseException:
        server.close()
        raise
    _run(service, server, f"memory listening on {server.endpoint}, archives in {root}")


def _server(listen: str, identity: Path, allow: list[Path], max_frame: int):  # noqa: ANN202
    from encmc_cli.net.transport import Server, load_identity, load_public

    me = load_identity(identity)
    allowed = [load_public(path) for path in allow] or None
    server = Server(listen, me, allowed, max_frame, log=_log)
    return server


def _run(service, server, started: str) -> None:  # noqa: ANN001
    """Serve until SIGINT, SIGTERM or SIGHUP: the loop ends at its next tick, work in progress is abandoned at its
    next safe point (nothing half-written is published), and the service says so and exits 0."""
    import signal

    from encmc_cli.crypto.groups import limit_fresh_bits

    # the process's own limit too: an archive it opens (a file put in its folder) costs no more than a message
    limit_fresh_bits(service.fresh_bits)

    from encmc_cli.infra import interrupts

    stopping: list[int] = []

    def stop(signum: int, frame: object) -> None:
        stopping.append(signum)
        interrupts.remember(signum)  # the writer and scaling threads stop at their next block

    for sig in interrupts.HANDLED:
        signal.signal(sig, stop)
    allowed = server.allowed.allowed
    _log(f"{started} (public key {server.public_key.decode()}; "
         + (f"clients: {len(allowed)} allowed)" if allowed else "any client on loopback)"))
    try:
        service.serve(should_stop=lambda: bool(stopping))
    finally:
        server.close()
    _log(f"stopped ({signal.Signals(stopping[0]).name})" if stopping else "stopped")
