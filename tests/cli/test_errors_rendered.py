"""Errors carry data and the command line renders them: an API error names the parameter as the API takes it
(``max_misses``), the same error on the command line names its flag (``--max-misses``) and exits 2; a usage
error is also the built-in ValueError it refines."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc

import encmc_cli as encmc
from encmc_cli.cli.render import described, flag
from encmc_cli.errors import EncmcError, ParameterError


def test_a_usage_error_is_a_value_error_and_says_its_parameter_as_the_api_takes_it() -> None:
    error = ParameterError("«max_misses» 0 is out of range", "give 1 or more")
    assert isinstance(error, ValueError) and isinstance(error, EncmcError)
    assert error.what == "max_misses 0 is out of range" and str(error) == "max_misses 0 is out of range; give 1 or more"
    assert error.parameters == ["max_misses"]
    assert described(error) == ("--max-misses 0 is out of range", "give 1 or more", 2)
    scenario = ParameterError("leave out «set:duration»=...")
    assert scenario.what == 'leave out overrides["duration"]=...' and described(scenario)[0] == "leave out --set duration=..."
    assert described(EncmcError("plot folder x is a file", "give «plot» a folder")) == (
        "plot folder x is a file", "give --plot a folder", 1)
    assert flag("exponents") == "--exponent" and flag("in_place") == "--in-place"


@pytest.mark.parametrize("call, api_text, cli", [
    (lambda tmp: encmc.record(tmp / "k.key", encmc.build_scenario("free", duration=0.1), out=tmp / "a.h5",
                              remote=encmc.Remote(controller_key=tmp / "c.zpub")), "controller_key without controller",
     ["record", "--key", "k.key", "--duration", "0.1", "--controller-key", "c.zpub", "--out", "a.h5"]),
    (lambda tmp: encmc.scale(tmp / "a.h5", 2), "exactly one of out FILE and in_place",
     ["scale", "a.h5", "--alpha", "2"]),
    (lambda tmp: encmc.generate_key(bits=12), "bits 12 is out of range", ["keygen", "--bits", "12", "--out", "z"]),
    (lambda tmp: encmc.build_scenario("free", duration=1.0, overrides={"duration": 2.0}),
     'duration and overrides["duration"] are both given',
     ["record", "--key", "k.key", "--duration", "1", "--set", "duration=2", "--out", "a.h5"]),
    (lambda tmp: encmc.build_scenario("free", duration=-1.0), "duration [s]: -1.0",
     ["record", "--key", "k.key", "--duration", "-1", "--out", "a.h5"]),
    (lambda tmp: encmc.study_delay(max_delay=0.01, step=0.02), "step 0.02 and max_delay 0.01 s",
     ["study", "delay", "--max-delay", "0.01", "--step", "0.02"]),
])
def test_the_api_names_the_parameter_and_the_command_line_its_flag(tmp_path: Path, sk128, call, api_text: str,
                                                                   cli: list[str]) -> None:
    encmc.save_key(sk128, tmp_path / "k")
    with pytest.raises(ParameterError) as info:
        call(tmp_path)
    assert api_text in info.value.what and "--" not in info.value.what + info.value.fix, info.value
    proc = run_encmc(*cli, cwd=tmp_path)
    flagged = described(info.value)[0]
    assert proc.returncode == 2 and flagged.split(":")[0].split(" is ")[0] in proc.stderr, proc.stderr
    assert_one_line_error(proc, flagged.split(" ")[0])
