"""The terminal as a user in a hurry leaves it: closed streams, a full stdout, a pipe closed early, an ASCII
locale, FIFOs where files belong; and shell completion.

encmc 0.2 printed tracebacks for a closed stdout or stdin, did the work and then exited with an internal error
for /dev/full and PYTHONIOENCODING=ascii, and hung forever on a FIFO given as an archive.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("terminal")
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=root).returncode == 0
    assert run_encmc("record", "--key", "k.key", "--duration", "0.3", "--out", "a.h5", cwd=root).returncode == 0
    assert run_encmc("scale", "a.h5", "--alpha", "2", "--out", "s.h5", cwd=root).returncode == 0
    return root


def _encmc() -> list[str]:
    exe = Path(sys.executable).with_name("encmc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "encmc_cli"]


def _shell(command: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["sh", "-c", command.replace("encmc", " ".join(_encmc()), 1)], cwd=cwd,
                          capture_output=True, text=True, timeout=300, env={**os.environ, **(env or {})})


@pytest.mark.parametrize("args", ["inspect a.h5", "inspect a.h5 --json", "scenarios", "--version", "--help",
                                  "record --key k.key --duration 0.1 --out never.h5"])
def test_a_closed_stdout_is_one_line_before_any_work(lab: Path, args: str) -> None:
    proc = _shell(f"encmc {args} >&-", lab)
    assert_one_line_error(proc, "standard output is closed")
    assert not (lab / "never.h5").exists()


@pytest.mark.parametrize("args", ["inspect a.h5", "inspect a.h5 --json", "scenarios free", "--version", "--help"])
def test_a_full_stdout_is_one_line(lab: Path, args: str) -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    proc = _shell(f"encmc {args} > /dev/full", lab)
    assert proc.returncode == 1
    assert_one_line_error(proc, "cannot write to standard output")
    assert "Exception ignored" not in proc.stderr


@pytest.mark.parametrize("args, written", [("keygen --bits 128 --out full", "full.key, full.pub"),
                                           ("export a.h5 --key k.key --out full.csv", "full.csv"),
                                           ("scale a.h5 --alpha 2 --out full.h5", "full.h5")])
def test_a_full_stdout_after_the_files_were_written_names_them(lab: Path, tmp_path: Path, args: str,
                                                              written: str) -> None:
    """The files are complete and in place before the result is printed: the one line says which they are."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    for name in ("a.h5", "k.key", "k.pub"):
        shutil.copy(lab / name, tmp_path / name)
    (tmp_path / "k.key").chmod(0o600)
    proc = _shell(f"encmc {args} > /dev/full", tmp_path)
    assert_one_line_error(proc, "cannot write to standard output", f"{written} had been written (complete)")
    assert all((tmp_path / name).is_file() for name in written.split(", "))


def test_a_pipe_closed_by_its_reader_ends_quietly(lab: Path) -> None:
    read, write = os.pipe()
    os.close(read)  # the reader has gone before the first byte
    try:
        proc = subprocess.run([*_encmc(), "inspect", "a.h5"], cwd=lab, stdout=write, stderr=subprocess.PIPE,
                              text=True, timeout=300)
    finally:
        os.close(write)
    assert proc.returncode == 141  # 128 + SIGPIPE, as shell tools end
    # nothing about the pipe: only the weak-key warning that inspecting a 128-bit archive always gives
    assert proc.stderr.splitlines() == [
        "warning: a.h5 is encrypted under a 128-bit key, which is breakable: for reproducing the paper only (use keys "
        "of 2048 bits or more for anything real)"]


def test_a_closed_stdin_at_a_passphrase_prompt_is_one_line(lab: Path) -> None:
    proc = _shell("encmc keygen --bits 128 --out sealed --passphrase <&-", lab)
    assert_one_line_error(proc, "no terminal")
    assert not list(lab.glob("sealed*"))


@pytest.mark.parametrize("args", [["inspect", "s.h5"], ["scenarios"], ["scenarios", "contact"],
                                  ["scale", "--help"], ["record", "--key", "k.key", "--duration", "0.1",
                                                        "--out", "ascii.h5", "--force"]])
def test_an_ascii_terminal_gets_ascii(lab: Path, args: list[str]) -> None:
    proc = run_encmc(*args, cwd=lab, env={"PYTHONIOENCODING": "ascii"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.isascii() and proc.stderr.isascii()
    if args[0] == "inspect":
        assert "(x)" in proc.stdout  # the controller's ⊗, spelled out
        widths = {len(line) for line in proc.stdout.splitlines()[1:] if line.startswith(("|", "+"))}
        assert len(widths) == 1, widths  # the table's border is straight: text was spelled before measuring
    if args == ["scale", "--help"]:
        assert "theta" in proc.stdout and "alpha" in proc.stdout


@pytest.mark.parametrize("command", [["inspect"], ["scale", "--alpha", "2", "--out", "o.h5"],
                                     ["export", "--key", "k.key", "--out", "o.csv"]])
def test_a_fifo_or_device_given_as_an_archive_is_refused_without_blocking(lab: Path, tmp_path: Path,
                                                                         command: list[str]) -> None:
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)
    for name in ("k.key", "k.pub"):
        (tmp_path / name).write_bytes((lab / name).read_bytes())
    (tmp_path / "k.key").chmod(0o600)
    for target in (str(fifo), "/dev/zero"):
        args = [command[0], target, *command[1:]]
        proc = run_encmc(*args, cwd=tmp_path, timeout=60)
        assert_one_line_error(proc, "not a regular file")
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.csv").exists()


def test_shell_completion_is_offered_and_completes_commands(tmp_path: Path) -> None:
    shown = run_encmc("--show-completion", "bash")
    assert shown.returncode == 0 and "_ENCMC_COMPLETE" in shown.stdout, shown.stderr
    completed = run_encmc(env={"_ENCMC_COMPLETE": "complete_bash", "COMP_WORDS": "encmc rec", "COMP_CWORD": "1"})
    assert completed.returncode == 0 and "record" in completed.stdout.split(), completed.stdout + completed.stderr
    options = run_encmc(env={"_ENCMC_COMPLETE": "complete_bash", "COMP_WORDS": "encmc scale --al",
                             "COMP_CWORD": "2"})
    assert "--alpha" in options.stdout.split() and "--alpha-bound" in options.stdout.split()
    home = tmp_path / "home"
    home.mkdir()
    installed = run_encmc("--install-completion", "bash", env={"HOME": str(home), "SHELL": "/bin/bash"})
    assert installed.returncode == 0, installed.stderr
    assert "encmc" in (home / ".bashrc").read_text()


def test_control_characters_in_names_keep_errors_on_one_line(lab: Path) -> None:
    proc = run_encmc("inspect", "no\nsuch.h5", cwd=lab)
    assert_one_line_error(proc, "no\\nsuch.h5", "does not exist")
    proc = run_encmc("record", "--key", "k.key", "--duration", "0.1", "--out", "bad\x1b[2Jname.h5", cwd=lab)
    assert_one_line_error(proc, "control character")
    assert "\x1b" not in proc.stderr and not list(lab.glob("bad*"))


def test_an_output_is_never_the_command_s_input(lab: Path, tmp_path: Path) -> None:
    archive = tmp_path / "archive.csv"  # an archive whose name says table
    archive.write_bytes((lab / "a.h5").read_bytes())
    for name in ("k.key", "k.pub"):
        (tmp_path / name).write_bytes((lab / name).read_bytes())
    (tmp_path / "k.key").chmod(0o600)
    before = archive.read_bytes()
    for command in ("export", "replay"):
        proc = run_encmc(command, "archive.csv", "--key", "k.key", "--out", "archive.csv", "--force", cwd=tmp_path)
        assert_one_line_error(proc, "is an input of this command")
    assert archive.read_bytes() == before


def test_ctrl_d_at_the_passphrase_prompt_is_no_passphrase_not_an_interrupt(tmp_path: Path) -> None:
    pty = pytest.importorskip("pty")
    import time
    pid, fd = pty.fork()
    if pid == 0:  # the child: encmc on a real terminal
        os.chdir(tmp_path)
        os.execv(_encmc()[0], [*_encmc(), "keygen", "--bits", "128", "--out", "sealed", "--passphrase"])
    seen = b""
    deadline = time.monotonic() + 120
    while b"passphrase:" not in seen and time.monotonic() < deadline:
        seen += os.read(fd, 4096)
    os.write(fd, b"\x04")  # Ctrl-D
    try:
        while chunk := os.read(fd, 4096):
            seen += chunk
    except OSError:  # the terminal closes with the child
        pass
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 1, seen
    assert b"no passphrase was given" in seen and b"Traceback" not in seen
    assert not list(tmp_path.glob("sealed*"))
