"""Helpers of the network tests: real services in subprocesses, on 127.0.0.1 and free ports only."""

from __future__ import annotations

import re
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from encmc_cli.net.transport import Client, generate_transport_keys, load_identity, load_public

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


class Service:
    """``encmc serve KIND`` in a subprocess; its stderr goes to a file the tests read."""

    def __init__(self, kind: str, folder: Path, identity: Path, *args: str, port: int | None = None,
                 command: list[str] | None = None) -> None:
        """Started on ``port``, or where none is given on port 0 (the system chooses, the service names it: no
        other test can take the port between its choice and the bind); a restart reuses the port. ``command``:
        what runs in place of ``encmc`` (an adversary's build of the service)."""
        self.kind, self.folder, self.identity, self.args = kind, folder, identity, args
        self.command = command
        self.port = port or 0
        self.log = folder / f"{kind}-{secrets.token_hex(4)}.log"
        self.proc: subprocess.Popen | None = None
        self.start()

    @property
    def address(self) -> str:
        return f"tcp://{LOOPBACK}:{self.port}"

    def start(self) -> None:
        exe = Path(sys.executable).with_name("encmc")
        command = self.command or ([str(exe)] if exe.exists() else [sys.executable, "-m", "encmc_cli"])
        self.proc = subprocess.Popen([*command, "serve", self.kind, "--listen", self.address, "--identity",
                                      str(self.identity), *self.args], stderr=open(self.log, "a"),
                                     stdout=subprocess.DEVNULL, cwd=self.folder)
        deadline = time.monotonic() + 30
        started = self.text().count("listening on")  # a restart appends to the same log
        while self.text().count("listening on") <= started:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"the {self.kind} service did not start: {self.text()}")
            time.sleep(0.05)
        bound = re.findall(rf"listening on tcp://{re.escape(LOOPBACK)}:(\d+)", self.text())
        assert bound, self.text()
        self.port = int(bound[-1])

    def text(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(timeout=30)

    def restart(self) -> None:
        self.stop()
        self.start()


def kept(root: Path) -> list[str]:
    """The names in a memory's folder but its record of owners (the service's own state, encmc_cli/net/owners.py)."""
    from encmc_cli.net.owners import RECORD

    return sorted(p.name for p in root.iterdir() if p.name != RECORD)


def zpub(prefix: Path) -> Path:
    return prefix.with_name(prefix.name + ".zpub")


def zkey(prefix: Path) -> Path:
    return prefix.with_name(prefix.name + ".zkey")


#: the raw clients opened, closed when the test's services stop (a test that fails midway leaves them open)
_RAW_CLIENTS: list[Client] = []


def raw_client(address: str, server: Path, identity: Path | None):
    """A bare DEALER socket with CURVE (for the protocol's own tests: frames the real client never sends)."""
    client = Client(address, load_public(zpub(server)), load_identity(zkey(identity)) if identity else None,
                    1 << 26)
    _RAW_CLIENTS.append(client)
    return client


@pytest.fixture(scope="session")
def tkeys(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Transport key pairs: the controller service, the memory service, a robot, a stranger."""
    folder = tmp_path_factory.mktemp("transport")
    out = {}
    for name in ("controller", "memory", "robot", "stranger"):
        generate_transport_keys(folder / name)
        out[name] = folder / name
    return out


@pytest.fixture
def services(tmp_path: Path):
    """Start services with ``services(kind, identity_prefix, *args)``; all are stopped at the end."""
    started: list[Service] = []

    def start(kind: str, identity: Path, *args: str, port: int | None = None,
              command: list[str] | None = None) -> Service:
        service = Service(kind, tmp_path, zkey(identity), *args, port=port, command=command)
        started.append(service)
        return service

    yield start
    while _RAW_CLIENTS:
        _RAW_CLIENTS.pop().close(linger=0)
    # SIGTERM first, as an operator stops a service: it exits through its own shutdown, so what the stop leaves
    # behind is what a user would see (and a measuring run, tools/mutation.py, gets the service's coverage data)
    for service in started:
        if service.proc.poll() is None:
            service.proc.terminate()
    hung = []
    for service in started:
        try:
            service.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            service.proc.kill()
            service.proc.wait()
            hung.append(service.kind)
    assert not hung, f"these services did not stop on SIGTERM within 15 s: {', '.join(hung)}"

