"""`encmc keygen`, `encmc selfcheck`, `--version` and `--help`, run as a user runs them."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

from conftest import assert_one_line_error, run_encmc

from encmc_cli import __version__
from encmc_cli.crypto import keyfiles


def test_version_and_help() -> None:
    assert run_encmc("--version").stdout.strip() == f"encmc {__version__}"
    proc = run_encmc("--help")
    assert proc.returncode == 0 and "keygen" in proc.stdout


def test_the_command_line_starts_without_the_loops_hdf5_or_the_signatures() -> None:
    """Building the CLI (what --help, --version and every argument error cost) loads encmc's API only when a
    command body uses it: no loop, no h5py, no cryptography, no MuJoCo at start-up (cli/deferred.py)."""
    code = ("import sys, encmc_cli.cli; heavy = ('h5py', 'cryptography', 'mujoco', 'encmc_cli.loops.saving', "
            "'encmc_cli.roles.plant', 'encmc_cli.memory.reader'); print([m for m in heavy if m in sys.modules])")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == "[]"


def test_keygen_paper_setting_warns_and_writes_0600(tmp_path: Path) -> None:
    proc = run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "paper"))
    assert proc.returncode == 0, proc.stderr
    assert "warning" in proc.stderr and "reproducing the paper only" in proc.stderr
    sk = keyfiles.load_secret_key(tmp_path / "paper.key")
    assert sk.public.group.bits == 128 and sk.public.group.name == "fresh"
    assert sk.public.fingerprint in proc.stdout
    assert stat.S_IMODE((tmp_path / "paper.key").stat().st_mode) == 0o600
    assert hex(sk.s) not in proc.stdout + proc.stderr


def test_keygen_default_is_named_group_without_warning(tmp_path: Path) -> None:
    proc = run_encmc("keygen", "--out", str(tmp_path / "k"), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["group"] == "ffdhe2048" and result["bits"] == 2048 and "warning" not in proc.stderr
    assert result["fingerprint"] == keyfiles.load_public_key(tmp_path / "k.pub").fingerprint


def test_keygen_refuses_to_overwrite(tmp_path: Path) -> None:
    assert run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "k")).returncode == 0
    before = (tmp_path / "k.key").read_bytes()
    assert_one_line_error(run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "k")),
                          "already exists", "--force")
    assert (tmp_path / "k.key").read_bytes() == before
    assert run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "k"), "--force").returncode == 0
    assert (tmp_path / "k.key").read_bytes() != before


def test_keygen_bad_arguments(tmp_path: Path) -> None:
    assert_one_line_error(run_encmc("keygen", "--bits", "16", "--out", str(tmp_path / "k")), "--bits 16")
    assert_one_line_error(run_encmc("keygen", "--bits", "3072", "--group", "ffdhe2048", "--out",
                                    str(tmp_path / "k")), "2048 bits, not 3072")
    assert_one_line_error(run_encmc("keygen", "--out", str(tmp_path / "missing" / "k")), "does not exist")
    assert not list(tmp_path.iterdir())
    assert run_encmc("keygen", "--group", "nonsense").returncode == 2


def test_selfcheck_passes_on_a_good_key_and_refuses_a_bad_one(tmp_path: Path) -> None:
    assert run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "k")).returncode == 0
    proc = run_encmc("selfcheck", "--key", str(tmp_path / "k.key"), "--json", "--trials", "3")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["ok"] is True and result["scale_arithmetic_ok"] is True
    assert result["scale_arithmetic"].startswith(("C ", "Python"))
    assert result["loop_arithmetic_ok"] is True and result["loop_arithmetic"].startswith(("C ", "Python"))
    assert_one_line_error(run_encmc("selfcheck", "--key", str(tmp_path / "k.pub")), "is a public key")
    (tmp_path / "bad.key").write_text("{}")
    # the mode is checked before a byte is read
    assert_one_line_error(run_encmc("selfcheck", "--key", str(tmp_path / "bad.key")), "readable by others")
    (tmp_path / "bad.key").chmod(0o600)
    assert_one_line_error(run_encmc("selfcheck", "--key", str(tmp_path / "bad.key")), "not an encmc key file")


def test_keygen_lattice_writes_a_ckks_pair_and_refuses_elgamals_options(tmp_path: Path) -> None:
    """`keygen --scheme lattice`: a CKKS pair whose secret file (0600) holds only the seed, whose public file holds
    the evaluation keys; ElGamal's options are refused in one line, and ElGamal's commands name the scheme."""
    from encmc_cli.crypto.lattice.keyfiles import load_lattice_secret_key
    from encmc_cli.crypto.lattice.publicfile import load_lattice_public_key

    proc = run_encmc("keygen", "--scheme", "lattice", "--out", str(tmp_path / "lat"), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["scheme"] == "ckks" and result["parameters"] == "ckks-8192" and result["modulus_bits"] <= 218
    sk = load_lattice_secret_key(tmp_path / "lat.key")
    assert sk.public.fingerprint == result["fingerprint"] == load_lattice_public_key(tmp_path / "lat.pub").fingerprint
    assert stat.S_IMODE((tmp_path / "lat.key").stat().st_mode) == 0o600
    assert sk.seed.hex() not in proc.stdout + proc.stderr
    for flags in (["--bits", "2048"], ["--group", "ffdhe2048"], ["--transport"]):
        refused = run_encmc("keygen", "--scheme", "lattice", *flags, "--out", str(tmp_path / "x"))
        assert_one_line_error(refused, f"{flags[0]} has no meaning for a lattice key")
        assert refused.returncode == 2 and not (tmp_path / "x.key").exists()
    assert_one_line_error(run_encmc("keygen", "--scheme", "lattice", "--out", str(tmp_path / "lat")), "exists")
    elgamal = run_encmc("randomness", str(tmp_path / "lat.pub"), "--seconds", "1", "--out", str(tmp_path / "r.rnd"))
    assert_one_line_error(elgamal, "is a lattice (ckks) key; this takes an ElGamal key")
    assert_one_line_error(run_encmc("selfcheck", "--key", str(tmp_path / "lat.key")), "lattice (ckks) key")
