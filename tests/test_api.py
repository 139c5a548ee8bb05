"""The public Python API: the package's example runs, results have one shape, the CLI is a face over the API."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

import encmc_cli as encmc
from encmc_cli.config import REGISTRY, SCENARIO_PARAMETERS
from encmc_cli.errors import EncmcError, ParameterError, WeakKeyWarning

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    """The one example: encmc_cli's docstring (README.md and the API's docstrings point to it)."""
    import encmc_cli

    return textwrap.dedent(encmc_cli.__doc__.split("::\n\n", 1)[1].split("\n\n", 1)[0])


def test_the_packages_example_runs_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The example, as a notebook user would paste it, in a fresh folder; README.md points to it and does not
    repeat it."""
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(_example(), "encmc_cli example", "exec"), namespace)  # noqa: S102 - our own docstring
    rep, rec, fig = namespace["rep"], namespace["rec"], namespace["fig"]
    assert (tmp_path / "c.h5").is_file() and (tmp_path / "c2.h5").is_file()
    assert rep.metrics["rms_reproduction_error"] < 0.05 * rep.metrics["target_range"]
    assert rec.metrics["steps"] == 750 and rep.trace["theta_f"].shape == (750,)
    assert rep.metrics["contact_steps"] > 100 and 0.7 < rep.metrics["tau_env_ratio"] < 1.3  # twice the force
    assert len(fig.axes) == 4 and [a.get_title()[:3] for a in fig.axes] == ["(e)", "(f)", "(g)", "(h)"]
    assert namespace["arc"].steps == 750 and (tmp_path / "lab.key").stat().st_mode & 0o777 == 0o600
    assert "encmc.record(" not in README.read_text(encoding="utf-8")  # one place


def test_results_share_one_shape(tmp_path: Path, sk128) -> None:
    with pytest.warns(WeakKeyWarning):
        key = encmc.generate_key(bits=128)
    rec = encmc.record(key, encmc.build_scenario("free", duration=0.4, seed=2), out=tmp_path / "f.h5")
    scaled = encmc.scale(tmp_path / "f.h5", (2, 1), out=tmp_path / "f2.h5")
    rep = encmc.replay(tmp_path / "f2.h5", key)
    for result in (rec, scaled, rep):
        assert isinstance(result, encmc.Result) and isinstance(result.metrics, dict)
        assert Path(result.archive).is_file()
        assert len(result.plot().axes) in (2, 4)
    assert scaled.trace is None and scaled.archive == tmp_path / "f2.h5"
    for result in (rec, rep):
        trace = result.trace
        assert all(v.shape == (20,) for v in trace.signals.values())
        assert trace.to_array().shape == (20, len(trace.names))
        assert trace.units["t"] == "s" and trace.units[trace.names[1]] in ("rad", "N m")
    # the reproduced motion is twice the recorded one: the archive holds the encoder's reading of θ_l, within
    # half a count of the true angle (doubled), plus the encoding's few units of 1/γ
    half_count = np.pi / rec.trace.scenario.arm.encoder_counts
    assert np.allclose(rep.trace["target_theta"], 2 * rec.trace["theta_l"], atol=2 * half_count + 1e-5)


def test_cli_json_has_the_api_metrics_keys(tmp_path: Path) -> None:
    """`encmc record|scale|replay --json` print what the API's .metrics hold, key for key."""
    key = encmc.generate_key(bits=2048)
    encmc.save_key(key, tmp_path / "k")
    rec = encmc.record(key, encmc.build_scenario("contact", duration=0.2), out=tmp_path / "a.h5")
    cli = json.loads(run_encmc("record", "--key", str(tmp_path / "k.key"), "--scenario", "contact", "--duration",
                               "0.2", "--out", str(tmp_path / "b.h5"), "--json").stdout)
    assert set(cli) == set(rec.metrics)
    scaled = encmc.scale(tmp_path / "a.h5", 2, out=tmp_path / "a2.h5")
    cli = json.loads(run_encmc("scale", str(tmp_path / "b.h5"), "--alpha", "2", "--out", str(tmp_path / "b2.h5"),
                               "--json").stdout)
    assert set(cli) == set(scaled.metrics)
    rep = encmc.replay(tmp_path / "a2.h5", key)
    cli = json.loads(run_encmc("replay", str(tmp_path / "b2.h5"), "--key", str(tmp_path / "k.key"),
                               "--json").stdout)
    assert set(cli) == set(rep.metrics)


def test_api_raises_the_cli_error_types(tmp_path: Path, sk128) -> None:
    with pytest.raises(ParameterError, match=r"arm\.J \[kg m\^2\]: 'heavy' is not a number"):
        encmc.record(sk128, encmc.build_scenario('free', overrides={"arm.J": "heavy"}), out=tmp_path / "x.h5")
    with pytest.raises(ParameterError, match="out of range"):
        encmc.build_scenario("free", overrides={"arm.J": -1.0})
    with pytest.raises(EncmcError, match="does not exist"):
        encmc.open_archive(tmp_path / "missing.h5")
    with pytest.raises(ParameterError, match="out of range"):
        encmc.generate_key(bits=10)
    assert not (tmp_path / "x.h5").exists()


def test_plots_never_change_the_backend(tmp_path: Path) -> None:
    """A notebook's backend stays as it is, and pyplot is never imported."""
    code = f"""
import matplotlib, sys, warnings
matplotlib.use("svg")
warnings.simplefilter("ignore")
import encmc_cli as encmc
key = encmc.generate_key(bits=128)
rec = encmc.record(key, encmc.build_scenario("free", duration=0.2), out={str(tmp_path / "p.h5")!r})
fig = rec.plot()
print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules, len(fig.axes))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ["svg", "False", "4"]


def test_every_scenario_parameter_is_in_the_registry_with_type_unit_range_and_help() -> None:
    names = set(encmc.build_scenario("free").parameters())
    assert names == {p.name for p in SCENARIO_PARAMETERS}
    for entry in REGISTRY.values():
        assert entry.kind in (int, float, str) and entry.help
        assert entry.parse(entry.default) == entry.default  # every default is valid
        if entry.kind is not str:
            assert entry.low is not None and entry.high is not None


def test_every_range_a_parameter_shows_holds_bounds_it_accepts() -> None:
    """The range in `encmc scenarios` and in a refusal is one a user can copy: a closed bound as printed is
    accepted (2π printed as 6.28319 was refused, being above 2π)."""
    for entry in REGISTRY.values():
        if entry.kind is str or entry.choices:
            continue
        low, high = entry.range_text().removesuffix(" or none").strip("[(]").split(", ")
        assert entry.parse(high) == entry.high, entry.name
        assert entry.kind(low) == entry.low, entry.name
        if not entry.low_open:
            assert entry.parse(low) == entry.low, entry.name


@pytest.mark.parametrize("text,why", [("abc", "is not a number"), ("nan", "is not finite"), ("inf", "is not finite"),
                                      ("-1", "out of range"), ("true", "is not a number")])
def test_set_refuses_bad_values_with_one_line(tmp_path: Path, text: str, why: str) -> None:
    encmc.save_key(encmc.generate_key(), tmp_path / "k")
    proc = run_encmc("record", "--key", str(tmp_path / "k.key"), "--set", f"arm.J={text}", "--out",
                     str(tmp_path / "r.h5"))
    assert_one_line_error(proc, "arm.J", why)
    assert not (tmp_path / "r.h5").exists()


def test_set_parses_types_from_the_registry() -> None:
    scenario = encmc.build_scenario("contact", overrides={"arm.substeps": "20", "environment.block_angle": "none",
                                                          "trajectory.kind": "sines", "controller.Ts": "0.01"})
    assert scenario.arm.substeps == 20 and isinstance(scenario.arm.substeps, int)
    assert scenario.environment.block_angle is None and scenario.Ts == 0.01
    with pytest.raises(ParameterError, match="whole number"):
        encmc.build_scenario("free", overrides={"arm.substeps": "2.5"})
    with pytest.raises(ParameterError, match="choices"):
        encmc.build_scenario("free", overrides={"trajectory.kind": "zigzag"})
    with pytest.raises(ParameterError, match="tunable"):
        encmc.build_scenario("free", overrides={"memory.chunk_rows": 8})


def test_scenarios_command_lists_scenarios_parameters_and_units() -> None:
    proc = run_encmc("scenarios", "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data == json.loads(json.dumps(encmc.scenarios()))
    assert data["scenarios"]["contact"]["parameters"]["environment.block_angle"] == 0.5
    one = json.loads(run_encmc("scenarios", "contact", "--json").stdout)
    assert {p["name"]: p["value"] for p in one["parameters"]}["environment.block_angle"] == 0.5
    text = run_encmc("scenarios").stdout
    assert "arm.J" in text and "kg m^2" in text and "scaling-contact" in text
    # 'scenarios NAME' of an unknown name: tests/reliability/test_probe_cases.py (--json, exit 2)


def test_weak_key_warns_once_per_use_and_loudly_on_the_cli(tmp_path: Path) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        encmc.generate_key(bits=128)
    assert [w.category for w in caught] == [WeakKeyWarning]
    proc = run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "weak"))
    assert proc.returncode == 0 and proc.stderr.count("warning:") == 1 and "breakable" in proc.stderr


def test_public_names_are_documented_with_examples_that_run() -> None:
    import doctest
    import pkgutil

    import encmc_cli.api

    for name in ("generate_key", "save_key", "load_key", "load_public_key", "record", "scale", "replay",
                 "open_archive", "export", "inspect", "selfcheck", "scenarios", "build_scenario"):
        doc = getattr(encmc, name).__doc__
        assert doc and "Examples" in doc and ">>>" in doc, name
    attempted = 0
    for module in pkgutil.iter_modules(encmc_cli.api.__path__):
        outcome = doctest.testmod(importlib.import_module(f"encmc_cli.api.{module.name}"),
                                  optionflags=doctest.ELLIPSIS)
        assert outcome.failed == 0, (module.name, outcome)
        attempted += outcome.attempted
    assert attempted >= 20


def _documented_parameters(doc: str) -> dict[str, str]:
    """numpydoc's Parameters section: {name: type} (a line "name : type", or "a, b" naming several)."""
    section = doc.split("Parameters\n    ----------\n", 1)[1].split("\n\n    Returns", 1)[0]
    out = {}
    for line in section.splitlines():
        if line.startswith("    ") and not line.startswith("     ") and " : " in line:
            names, kind = line.strip().split(" : ", 1)
            for name in names.split(", "):
                out[name] = kind
    return out


def test_every_public_function_documents_every_parameter_with_its_type() -> None:
    """As python-control's docstrings_test: each public function of the API lists each of its parameters in
    its numpydoc Parameters section, with a type, and nothing it does not take; none takes more than 9."""
    import inspect

    import encmc_cli.api

    checked = 0
    for name in encmc_cli.api.__all__:
        function = getattr(encmc_cli.api, name)
        if not inspect.isfunction(function):
            continue
        parameters = list(inspect.signature(function).parameters)
        assert len(parameters) <= 9, (name, len(parameters))
        if not parameters:
            continue
        doc = inspect.getdoc(function) or ""
        assert "Parameters\n----------\n" in doc, f"{name} has no Parameters section"
        documented = _documented_parameters(function.__doc__)
        assert set(documented) == set(parameters), (name, sorted(set(parameters) ^ set(documented)))
        assert all(kind.strip() for kind in documented.values()), name
        checked += 1
    assert checked >= 20


def test_a_figure_that_cannot_be_written_says_the_result_itself_is_complete(tmp_path: Path, sk128) -> None:
    """The figure is written last: where it fails (here a folder appears under its name while the loop runs),
    the error says that the archive (record) or the table (replay) was written and is complete."""
    figures = tmp_path / "figs"
    figures.mkdir()

    def block(name: str):  # noqa: ANN202 - an on_step that puts a folder where the figure goes
        return lambda done, total: (figures / name).mkdir(exist_ok=True)

    with pytest.raises(EncmcError, match=r"\(the figure only: .*c\.h5 was written and is complete\)"):
        encmc.record(sk128, encmc.build_scenario("free", duration=0.2), out=encmc.Outputs(tmp_path / "c.h5",
                     plot=figures), loop=encmc.Loop(on_step=block("c-saving.png")))
    assert (tmp_path / "c.h5").is_file()
    with pytest.raises(EncmcError, match=r"\(the figure only: .*r\.csv was written and is complete\)"):
        encmc.replay(tmp_path / "c.h5", sk128, out=encmc.Outputs(tmp_path / "r.csv", plot=figures),
                     loop=encmc.Loop(on_step=block("c-loading.png")))
    assert (tmp_path / "r.csv").is_file()


def test_the_figures_are_fit_to_publish(tmp_path: Path, sk128) -> None:
    """Legends off the data (under each panel), torques in mN m as in the tables, α and the archive's name in a
    replay's title, ciphertext panels that show both components as fractions of p."""
    rec = encmc.record(sk128, encmc.build_scenario("contact", duration=0.6, seed=1), out=tmp_path / "c.h5")
    encmc.scale(tmp_path / "c.h5", (1, 2), out=tmp_path / "c2.h5")
    rep = encmc.replay(tmp_path / "c2.h5", sk128)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    for fig, title in ((rec.plot(), None), (rep.plot(), "c2.h5 on contact, α = (1, 2)")):
        FigureCanvasAgg(fig).draw()  # lays the figure out as saving it does
        assert title is None or title in fig._suptitle.get_text()
        angle, torque, enc_theta, enc_tau = fig.axes
        assert torque.get_ylabel() == "torque [mN m]"
        for ax in (angle, torque, enc_theta, enc_tau):
            legend = ax.get_legend()
            renderer = fig.canvas.get_renderer()
            assert legend.get_window_extent(renderer).y1 < ax.get_window_extent(renderer).y0  # under the panel
        for ax in (enc_theta, enc_tau):
            c1, c2 = ax.get_lines()
            assert (c1.get_label(), c2.get_label()) == ("c1 = g^r", "c2 = m h^r") and ax.get_ylabel() == "component / p"
            for line in (c1, c2):
                y = line.get_ydata()
                assert 0 < y.min() and y.max() < 1 and line.get_markersize() <= 2
