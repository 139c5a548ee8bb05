"""A usage error exits 2, a failure 1 (README: the command line): every class of usage error is a ParameterError,
checked through the API (one process), and the mapping to exit codes and to JSON through a few real commands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc, write_long_archive

from encmc_cli import api
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.crypto.groups import fresh_group
from encmc_cli.memory import edits


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("usage")
    write_long_archive(root, 2048)
    return root


def _cases(lab: Path) -> dict[str, tuple]:
    source, key, memory = lab / "source.h5", lab / "k.key", "encmc://127.0.0.1:9"  # port 9: nobody is asked
    return {
        # options that contradict each other
        "scale --out and --in-place": (lambda: api.scale(source, 2, out=lab / "x.h5", in_place=True),
                                       "exactly one of out"),
        "scale with neither": (lambda: api.scale(source, 2), "exactly one of out"),
        "scale --out the source": (lambda: api.scale(source, 2, out=source), "names the source"),
        "concat --out a source": (lambda: api.concat([source, source], out=source), "names a source archive"),
        "concat of one archive": (lambda: api.concat([source], out=lab / "x.h5"), "at least two"),
        "cut --start after --end": (lambda: api.cut(source, 2, 1, out=lab / "x.h5"), "do not select a part"),
        "cut --start nan": (lambda: api.cut(source, float("nan"), None, out=lab / "x.h5"), "finite"),
        "cut selecting no whole step": (lambda: api.cut(source, 0.001, 0.002, out=lab / "x.h5"), "no whole step"),
        "record --sign-key to a memory": (lambda: api.record(key, api.build_scenario("free", duration=0.1),
                                                             out=f"{memory}/x.h5", sign_key=lab / "nosigner.sign"),
                                          "sign_key with a memory address"),
        "a memory without --memory-key": (lambda: api.inspect(f"{memory}/source.h5"), "give memory_key"),
        "keygen --group ffdhe2048 --bits 3072": (lambda: api.generate_key(bits=3072, group="ffdhe2048"),
                                                 "drop bits or group"),
        "scale a file into a memory": (lambda: api.scale(source, 2, out=f"{memory}/x.h5"), "one side"),
        # an option that does not fit the archive named
        "scale a joint it lacks": (lambda: api.scale(source, {"elbow": (2, 1)}, out=lab / "x.h5"), "elbow"),
        "retime to under two steps": (lambda: api.retime(source, 1e-4, out=lab / "x.h5"), "nothing of the motion"),
        # option values out of range or malformed
        "retime --factor 0": (lambda: api.retime(source, 0, out=lab / "x.h5"), "factor 0.0 must"),
        "retime --factor nan": (lambda: api.retime(source, float("nan"), out=lab / "x.h5"), "factor nan must"),
        "retime --gain 0": (lambda: api.retime(source, 2, out=lab / "x.h5", gain=0), "gain 0 must"),
        "--alpha 1e": (lambda: edits.parse_alpha("1e"), "not a number"),
        "--alpha 'yaw=2,1;'": (lambda: edits.parse_alpha("yaw=2,1;"), "empty entry"),
        "--alpha ';yaw=2,1'": (lambda: edits.parse_alpha(";yaw=2,1"), "empty entry"),
        "record --scenario bogus": (lambda: api.record(key, "bogus", out=lab / "x.h5"), "unknown scenario"),
        "record --set robot.model=bogus": (lambda: api.record(key, api.build_scenario('free', overrides={"robot.model": "bogus"}), out=lab / "x.h5"), "unknown robot model"),
        "keygen --group bogus": (lambda: api.generate_key(group="bogus"), "unknown group"),
        "keygen --group fresh --bits 32": (lambda: api.generate_key(bits=32, group="fresh"), "out of range"),
        "a fresh group of 32 bits": (lambda: fresh_group(32), "at least"),
        "a name too long": (lambda: api.scale(source, 2, out=lab / ("x" * 200 + ".h5")), "too long"),
        # an output named like another format, on files and on a memory
        "record --out x.npz": (lambda: api.record(key, api.build_scenario('free', duration=0.1), out=lab / "x.npz"), "an archive is HDF5"),
        "record --out encmc://…/x.PNG": (lambda: api.record(key, api.build_scenario('free', duration=0.1), out=f"{memory}/x.PNG"),
                                        "an archive is HDF5"),
        "export --out x.txt": (lambda: api.export(source, key, lab / "x.txt"), "x.txt"),
        "an output name with a newline": (lambda: api.scale(source, 2, out=lab / "x\n.h5"), "control character"),
        # the α bound on a memory: refused here, before the memory is asked (it checks too)
        "scale on a memory beyond the α bound": (lambda: api.scale(f"{memory}/source.h5", 11, in_place=True),
                                                 "exceeds the declared α bound"),
        "an output name ending in a space": (lambda: api.scale(source, 2, out=lab / "x.h5 "), "ends with a space"),
        "replay --scenario of another robot": (lambda: api.replay(source, key, scenario="arm2-contact"),
                                               "recorded on 'builtin'"),
        "study delay --step 1e-300": (lambda: api.study_delay(scenarios=["free"], step=1e-300), "more than 1000"),
        "study quantization --exponent 400": (lambda: api.study_quantization(bits=[128], scenarios=["free"], exponents=[400]), "10^400"),
        "scale onto the source's memory by another name": (lambda: api.scale(f"{memory}/source.h5", 2,
                                                                              out="encmc://localhost:9/x.h5"),
                                                            "give memory_key"),  # localhost is 127.0.0.1: no refusal
        "scale on a memory to x.npz": (lambda: api.scale(f"{memory}/source.h5", 2, out=f"{memory}/x.npz"),
                                       "an archive is HDF5"),
    }


_NAMES = list(_cases(Path("/")))


@pytest.mark.parametrize("name", _NAMES)
def test_every_usage_error_is_a_parameter_error(lab: Path, name: str) -> None:
    call, needle = _cases(lab)[name]
    with pytest.raises(ParameterError) as caught:
        call()
    assert needle in str(caught.value), caught.value
    assert " --" not in str(caught.value).replace("encmc keygen --transport", ""), "an API error names a CLI flag"
    assert not [p for p in lab.iterdir() if p.name.startswith("x")], "an output was written"


def test_what_the_files_hold_is_a_failure_not_a_usage_error(lab: Path, tmp_path: Path) -> None:
    """The other side of the rule: a missing or corrupt archive, or an existing output, exits 1."""
    (tmp_path / "bad.h5").write_bytes(b"not HDF5")
    (tmp_path / "taken.h5").write_bytes(b"keep")
    for call in (lambda: api.scale(tmp_path / "missing.h5", 2, out=tmp_path / "o.h5"),
                 lambda: api.scale(tmp_path / "bad.h5", 2, out=tmp_path / "o.h5"),
                 lambda: api.scale(lab / "source.h5", 2, out=tmp_path / "taken.h5")):
        with pytest.raises(EncmcError) as caught:
            call()
        assert not isinstance(caught.value, ParameterError), caught.value
    assert (tmp_path / "taken.h5").read_bytes() == b"keep"


def test_the_memory_refuses_a_name_of_another_format_itself() -> None:
    """A client that does not check (another program) is refused by the service: 'x.PNG' is not stored as
    'x.PNG.h5'."""
    from encmc_cli.net.memory_service import archive_name
    from encmc_cli.net.protocol import ProtocolError

    assert archive_name("x", new=True) == "x.h5" and archive_name("x.h5", new=True) == "x.h5"
    for name in ("x.PNG", "x.npz", "x.h5.json", "x.key"):
        with pytest.raises(ProtocolError, match="an archive is HDF5"):
            archive_name(name, new=True)
        assert archive_name(name) == f"{name}.h5"  # a source stored under that name before is still found


@pytest.mark.parametrize("args, code", [
    (["scale", "source.h5", "--alpha", "2", "--out", "x.h5", "--in-place"], 2),
    (["retime", "source.h5", "--factor", "0", "--out", "x.h5"], 2),
    (["record", "--key", "k.key", "--scenario", "bogus", "--out", "x.h5"], 2),
    (["scale", "source.h5", "--alpha", "elbow=2,1", "--out", "x.h5"], 2),
    (["scale", "missing.h5", "--alpha", "2", "--out", "x.h5"], 1),
])
def test_the_command_line_exits_2_for_a_usage_error_and_1_for_a_failure(lab: Path, args: list[str],
                                                                          code: int) -> None:
    proc = run_encmc(*args, "--json", cwd=lab)
    assert proc.returncode == code, proc.stderr
    assert_one_line_error(proc)
    reply = json.loads(proc.stdout)
    assert reply["error"] and reply["fix"], reply
    assert not (lab / "x.h5").exists()


def test_a_flag_given_a_value_is_json_with_a_fix_too(lab: Path) -> None:
    proc = run_encmc("study", "delay", "--json=1", cwd=lab)
    assert proc.returncode == 2
    assert json.loads(proc.stdout) == {"error": "Option '--json' does not take a value",
                                       "fix": "see 'encmc study delay --help'"}


def test_inspect_json_of_a_missing_archive_has_the_error_and_the_checks(lab: Path) -> None:
    proc = run_encmc("inspect", "missing.h5", "--json", cwd=lab)
    assert proc.returncode == 1
    report = json.loads(proc.stdout)
    assert "does not exist" in report["error"] and report["fix"]
    assert report["checks"][0]["name"] == "readable" and not report["checks"][0]["ok"]


def test_numbers_are_read_alike_by_every_option() -> None:
    """--alpha, --set and Typer's own options all read Python's number syntax: '1_000' is a thousand in each
    (refusing it in --alpha alone, as this session first did, made --alpha the odd one out)."""
    from encmc_cli.config import scenario_parameter

    assert edits.parse_alpha("1_000,2") == (1000.0, 2.0)
    assert scenario_parameter("gains.phi").parse("1_000") == 1000.0


def test_keygen_transport_refuses_the_scheme_keys_options(tmp_path: Path) -> None:
    """A probe found `keygen --transport --passphrase` writing the CURVE secret in the clear, and --bits, --group
    and --full-exponents ignored: each is now a usage error, and nothing is written."""
    (tmp_path / "pp").write_text("a passphrase\n")
    (tmp_path / "pp").chmod(0o600)
    for option in (["--passphrase-file", "pp"], ["--bits", "3072"]):
        proc = run_encmc("keygen", "--transport", *option, "--out", "t", "--json", cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        assert_one_line_error(proc, option[0], "not a transport key pair")
        assert json.loads(proc.stdout)["fix"].startswith(f"leave out {option[0]}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pp"]


@pytest.mark.parametrize("alpha", [1.4e-6, 3.3e-6, 1e-9])
def test_the_gain_a_refusal_suggests_is_one_that_is_accepted(lab: Path, alpha: float) -> None:
    """The probe's case: the fix said '--gain 1e+06', the very gain refused."""
    with pytest.raises(ParameterError, match=r"raise gain \(e.g. gain ") as caught:
        api.scale(lab / "source.h5", (alpha, 1), out=lab / "g.h5")
    suggested = float(caught.value.fix.split("gain ")[-1].rstrip(")"))
    assert suggested > edits.DEFAULT_GAIN_ALPHA
    edits.check_factors([alpha, 1.0], suggested, None)  # accepted: what the scaling checks about α and γ_α


@pytest.mark.parametrize("option, value, parameter", [("duration", 0.0, "duration"), ("duration", -5.0, "duration"),
                                                      ("duration", float("nan"), "duration"),
                                                      ("seed", -3, "trajectory.seed")])
def test_a_refused_option_is_named_as_it_was_given(option: str, value: float, parameter: str) -> None:
    """duration=0 is answered in the parameter's own terms ('e.g. duration 15.0'; on the command line 'e.g.
    --duration 15.0'), not --set's ('duration=15.0'); overrides={"duration": 0} keeps --set's."""
    from encmc_cli.cli.render import described

    with pytest.raises(ParameterError) as flag:
        api.build_scenario("free", **{option: value})
    assert flag.value.what.startswith(option) and f"e.g. {option} " in flag.value.fix
    assert "=" not in flag.value.fix
    what, fix, code = described(flag.value)
    assert what.startswith(f"--{option}") and f"e.g. --{option} " in fix and code == 2
    with pytest.raises(ParameterError) as setting:
        api.build_scenario("free", overrides={parameter: value})
    assert setting.value.what.startswith(f"parameter {parameter}") and f"e.g. {parameter}=" in setting.value.fix


def test_record_duration_zero_suggests_the_option_itself(lab: Path) -> None:
    proc = run_encmc("record", "--key", "k.key", "--out", "x.h5", "--duration", "0", cwd=lab)
    assert proc.returncode == 2
    assert_one_line_error(proc)
    assert "e.g. --duration 15.0" in proc.stderr and "duration=" not in proc.stderr
    assert not (lab / "x.h5").exists()


def test_a_typo_is_one_clause_with_its_suggestion_then_the_fix() -> None:
    """Typer's "No such command 'recrod'. Did you mean 'record'?" reads as one clause before "; see ...", not as
    a question followed by a semicolon."""
    proc = run_encmc("recrod")
    assert proc.returncode == 2
    assert_one_line_error(proc, "No such command 'recrod' (did you mean 'record'?); see 'encmc --help'")
