"""The ``encmc`` Typer app and its entry point: every failure one line on stderr, never a traceback."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import warnings
from pathlib import Path

import typer
from rich.markup import escape

from encmc_cli import __version__
from encmc_cli.cli import streams
from encmc_cli.cli.helpstyle import Commands
from encmc_cli.cli.render import described, emit_json, err, fail, flag, interrupted, out, path_error, warn
from encmc_cli.errors import EncmcError, EncmcWarning, WeakKeyWarning
from encmc_cli.infra import interrupts

app = typer.Typer(
    name="encmc",
    cls=Commands,  # commands in the workflow's order, metavars that say what a value is (cli/helpstyle.py)
    help="Encrypted motion-copying: record, scale and replay robot motion as ElGamal ciphertexts.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts are plain: their "[default: …]" and "[rad]" are text, not markup
)


def _version(value: bool) -> None:
    if value:
        out.print(f"encmc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Show the version."),
) -> None:
    """Encrypted motion-copying (Takanashi, Teranishi, Kogiso: Secure Motion-Copying via Homomorphic Encryption)."""


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """encmc's own warnings (weak keys, disclosures) as one 'warning:' line; others as Python prints them. A weak
    key is said once per command (or service): the key, its archives and their copies all say the same."""
    if issubclass(category, WeakKeyWarning):
        if _weak_said:
            return
        _weak_said.append(True)
    if issubclass(category, EncmcWarning):
        warn(message.render(flag) if isinstance(message, EncmcWarning) else str(message))
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_weak_said: list[bool] = []


_default_showwarning = warnings.showwarning

#: Exit code of an interrupted command (128 + SIGINT, as shells report it).
INTERRUPTED = 130


def main() -> None:
    """Console entry point: every failure is one line on stderr (usage errors exit 2, others 1), never a
    traceback; ENCMC_DEBUG=1 shows the traceback of an internal error."""
    try:
        streams.install()
        _run()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except streams.BrokenPipe:
        code = streams.BROKEN_PIPE
    except KeyboardInterrupt:  # before _run's own handling began
        err.print("[bold red]error:[/] interrupted; nothing was written")
        code = interrupts.exit_code()
    except EncmcError as exc:  # outside a command: stdout closed, or --help and --version unable to print
        fail(*described(exc)[:2])
        code = 1
    try:  # the interpreter flushes stdout once more at exit: a failure there is reported here, not as noise
        sys.stdout.flush()
    except streams.BrokenPipe:
        code = code or streams.BROKEN_PIPE
    except EncmcError as exc:
        if code == 0:
            fail(*described(exc)[:2])
            code = 1
    if code in (1, streams.BROKEN_PIPE):
        streams.silence_stdout()
    sys.exit(code)


def _one_clause(message: str) -> str:
    """Typer's message as the first half of "what; fix", without its full stop, a second sentence in brackets:
    "No such command 'recrod'. Did you mean 'record'?" as "No such command 'recrod' (did you mean 'record'?)"."""
    first, sep, rest = message.rstrip(".").partition(". ")
    return f"{first} ({rest[:1].lower()}{rest[1:]})" if sep and rest else first


def _interrupted() -> None:
    err.print(f"[bold red]error:[/] {escape(interrupted())}")
    sys.exit(interrupts.exit_code())


#: What ``--install-completion`` (Typer's) writes to, under the home folder.
_COMPLETION_FILES = (".bashrc", ".bash_completions/encmc.sh", ".zshrc", ".zfunc/_encmc",
                     ".config/fish/completions/encmc.fish")


def _check_completion_targets() -> None:
    """Before Typer installs completion: a FIFO where it appends would block forever, a folder or a file where
    it expects the other gives a traceback; refuse those with one line."""
    home = Path.home()
    for name in _COMPLETION_FILES:
        path = home / name
        for parent in list(reversed(path.relative_to(home).parents))[1:]:
            if (home / parent).exists() and not (home / parent).is_dir():
                raise EncmcError(f"{home / parent} is not a folder", "move it away to install completion")
        if path.exists() and not path.is_file():
            raise EncmcError(f"{path} is not a regular file", "move it away to install completion")


def _asks_for_json(args: list[str]) -> bool:
    """Whether the command line has ``--json`` as an option (not after ``--``, where it would be an argument)."""
    options = args[: args.index("--")] if "--" in args else args
    return any(arg == "--json" or arg.startswith("--json=") for arg in options)  # '--json=1': Click refuses it


def _command_path(args: list[str]) -> str:
    """'encmc COMMAND' ('encmc GROUP COMMAND') for a usage error Click raised before it made a context (an option
    given a value it does not take), as far as the words name our commands."""
    path, typer_app = ["encmc"], app
    for word in (arg for arg in args if not arg.startswith("-")):
        commands = {c.name or c.callback.__name__.replace("_", "-") for c in typer_app.registered_commands
                    if c.callback}
        groups = {g.name: g.typer_instance for g in typer_app.registered_groups if g.name}
        if word in groups:
            path.append(word)
            typer_app = groups[word]
            continue
        if word in commands:
            path.append(word)
        break
    return " ".join(path)


def _run() -> None:
    if "--install-completion" in sys.argv[1:]:
        _check_completion_targets()
    from encmc_cli.cli.commands import register

    register(sys.argv[1:])  # already done by the console script's start (entry.py); here for a direct call
    interrupts.install()
    warnings.simplefilter("always", EncmcWarning)
    warnings.filterwarnings("ignore", category=RuntimeWarning)  # numpy's on NaN or empty data: the result says it
    warnings.showwarning = _show_warning
    try:
        interrupts.check()  # a signal during the start-up that an import swallowed
        code = app(standalone_mode=False)  # without standalone mode an Exit inside a command is returned
        if code == INTERRUPTED:  # Typer turns Ctrl-C (and EOF at a prompt) into a silent 130
            raise KeyboardInterrupt
        # The work is done and published: a Ctrl-C during the interpreter's teardown must not turn a success
        # into death by signal (it would, with no message, once the handlers below are gone).
        for sig in interrupts.HANDLED:
            signal.signal(sig, signal.SIG_IGN)
        sys.exit(code if isinstance(code, int) else 0)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        _interrupted()
    except typer.TyperException as exc:  # Typer's usage errors (exit code 2) and its other failures
        if type(exc).__name__ == "NoArgsIsHelpError":  # bare `encmc` or a bare group: show the help
            err.print(exc.format_message(), markup=False, highlight=False)
            sys.exit(2)
        ctx = getattr(exc, "ctx", None)
        what = _one_clause(exc.format_message())
        fix = f"see '{ctx.command_path if ctx is not None else _command_path(sys.argv[1:])} --help'"
        if _asks_for_json(sys.argv[1:]):  # a program reading the JSON gets an object for a usage error too
            with contextlib.suppress(EncmcError):
                emit_json({"error": what, "fix": fix})
        err.print(f"[bold red]error:[/] {escape(what)}{escape('; ' + fix if fix else '')}")
        sys.exit(getattr(exc, "exit_code", 1))
    except (EncmcError, streams.BrokenPipe):
        raise
    except OSError as exc:  # the environment's doing (a name too long, a symlink loop, permissions), not a bug
        fail(*path_error(exc))
        sys.exit(1)
    except Exception as exc:  # a bug: still no traceback for the user, unless asked for
        if interrupts.pending():  # a signal surfaced as another exception (raised inside a library's code)
            _interrupted()
        if "_ENCMC_COMPLETE" in os.environ and isinstance(exc, KeyError):  # completion run by hand
            fail("shell completion was asked for without the shell's COMP_WORDS and COMP_CWORD",
                 "let the shell call it: encmc --install-completion")
            sys.exit(1)
        if os.environ.get("ENCMC_DEBUG"):
            raise
        err.print(f"[bold red]internal error:[/] {escape(type(exc).__name__)}: {escape(str(exc))}; set "
                  "ENCMC_DEBUG=1 for a traceback and please report it")
        sys.exit(1)
