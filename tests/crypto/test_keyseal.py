"""The secret key at rest: passphrase sealing (scrypt + AES-GCM) and refusal of readable key files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli.cli import render
from encmc_cli.crypto import keyfiles, secret
from encmc_cli.errors import KeyFileError


@pytest.fixture
def sealed(tmp_path: Path, sk128) -> Path:
    _, key = keyfiles.save_key_pair(sk128, tmp_path / "k", passphrase=b"correct horse")
    return key


def test_sealed_key_round_trip_and_no_plain_s(sealed: Path, sk128) -> None:
    data = json.loads(sealed.read_text())
    assert "s" not in data and data["s_sealed"]["kdf"] == "scrypt" and data["s_sealed"]["cipher"] == "aes-256-gcm"
    assert hex(sk128.s)[2:] not in sealed.read_text()
    assert keyfiles.load_secret_key(sealed, passphrase=lambda: b"correct horse").s == sk128.s
    assert keyfiles.load_public_key(sealed) == sk128.public  # the public part needs no passphrase


def test_wrong_missing_or_empty_passphrase(sealed: Path, sk128, tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="wrong passphrase"):
        keyfiles.load_secret_key(sealed, passphrase=lambda: b"battery staple")
    with pytest.raises(KeyFileError, match="protected by a passphrase") as missing:
        keyfiles.load_secret_key(sealed)
    assert missing.value.parameters == ["passphrase"]  # named as the API's keyword; the CLI renders its flag
    assert render.described(missing.value)[1] == "give its --passphrase-file"
    with pytest.raises(KeyFileError, match="empty"):
        keyfiles.save_key_pair(sk128, tmp_path / "e", passphrase=b"")


def test_sealed_s_is_bound_to_its_public_key(sealed: Path, tmp_path: Path) -> None:
    other = secret.generate(128)
    _, other_path = keyfiles.save_key_pair(other, tmp_path / "o", passphrase=b"correct horse")
    moved = json.loads(other_path.read_text())
    moved["s_sealed"] = json.loads(sealed.read_text())["s_sealed"]  # s of k under o's public key
    other_path.write_text(json.dumps(moved))
    with pytest.raises(KeyFileError, match="wrong passphrase \\(or the sealed key was altered\\)"):
        keyfiles.load_secret_key(other_path, passphrase=lambda: b"correct horse")


@pytest.mark.parametrize("field, value", [("ciphertext", "00"), ("n", 3), ("salt", "zz"), ("kdf", "md5")])
def test_damaged_seal_fails_clearly(sealed: Path, field: str, value) -> None:
    data = json.loads(sealed.read_text())
    data["s_sealed"][field] = value
    sealed.write_text(json.dumps(data))
    with pytest.raises(KeyFileError) as info:
        keyfiles.load_secret_key(sealed, passphrase=lambda: b"correct horse")
    assert str(sealed) in str(info.value)


def test_secret_key_readable_by_others_is_refused(tmp_path: Path, sk128) -> None:
    _, key = keyfiles.save_key_pair(sk128, tmp_path / "k")
    for mode in (0o640, 0o604, 0o644):
        os.chmod(key, mode)
        with pytest.raises(KeyFileError, match=f"readable by others \\(mode {mode:04o}\\).*chmod 600"):
            keyfiles.load_secret_key(key)
    os.chmod(key, 0o400)
    assert keyfiles.load_secret_key(key).s == sk128.s


def test_cli_passphrase_from_file_env_or_nowhere(tmp_path: Path) -> None:
    (tmp_path / "pw").write_text("correct horse\n")
    (tmp_path / "bad").write_text("nope\n")
    made = run_encmc("keygen", "--bits", "128", "--out", "k", "--passphrase-file", "pw", "--json", cwd=tmp_path)
    assert made.returncode == 0, made.stderr
    assert json.loads(made.stdout)["passphrase_protected"] is True
    ok = run_encmc("selfcheck", "--key", "k.key", "--trials", "1", "--passphrase-file", "pw", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    env = run_encmc("record", "--key", "k.key", "--duration", "0.1", "--out", "r.h5", cwd=tmp_path,
                    env={"ENCMC_PASSPHRASE_FILE": str(tmp_path / "pw")})
    assert env.returncode == 0, env.stderr
    assert_one_line_error(run_encmc("selfcheck", "--key", "k.key", "--passphrase-file", "bad", cwd=tmp_path),
                          "wrong passphrase")
    assert_one_line_error(run_encmc("export", "r.h5", "--key", "k.key", "--out", "r.csv", cwd=tmp_path),
                          "no terminal")
    assert_one_line_error(run_encmc("selfcheck", "--key", "k.key", "--passphrase-file", "missing", cwd=tmp_path),
                          "cannot read the passphrase file")
    assert not (tmp_path / "r.csv").exists()
    os.chmod(tmp_path / "k.key", 0o644)
    assert_one_line_error(run_encmc("selfcheck", "--key", "k.key", "--passphrase-file", "pw", cwd=tmp_path),
                          "readable by others", "chmod 600")


def test_passphrase_prompt_on_a_terminal(tmp_path: Path) -> None:
    """The prompt path, through a real pseudo-terminal: keygen asks twice, selfcheck once."""
    import pty
    import select
    import sys
    import time

    exe = str(Path(sys.executable).with_name("encmc"))

    def converse(args: list[str], answers: list[bytes]) -> tuple[int, bytes]:
        pid, fd = pty.fork()
        if pid == 0:  # child: the encmc command on the terminal
            os.chdir(tmp_path)
            os.execv(exe, [exe, *args])
        seen, transcript = b"", b""
        pending = list(answers)
        while True:
            ready, _, _ = select.select([fd], [], [], 30)
            if not ready:
                break
            try:
                chunk = os.read(fd, 1024)
            except OSError:
                break
            if not chunk:
                break
            seen += chunk
            transcript += chunk
            if pending and seen.rstrip().endswith((b"passphrase:", b"again:")):
                time.sleep(0.2)  # let getpass turn echo off first (it flushes what was typed before)
                os.write(fd, pending.pop(0) + b"\n")
                seen = b""  # answer each prompt once
        _, status = os.waitpid(pid, 0)
        return os.waitstatus_to_exitcode(status), transcript

    code, text = converse(["keygen", "--bits", "128", "--out", "t", "--passphrase"], [b"s3cret", b"s3cret"])
    assert code == 0, text
    assert "s_sealed" in (tmp_path / "t.key").read_text()
    assert b"s3cret" not in text  # not echoed
    code, text = converse(["selfcheck", "--key", "t.key", "--trials", "1"], [b"s3cret"])
    assert code == 0, text
    assert b"s3cret" not in text
    code, text = converse(["selfcheck", "--key", "t.key", "--trials", "1"], [b"wrong"])
    assert code == 1 and b"wrong passphrase" in text
    code, text = converse(["keygen", "--bits", "128", "--out", "u", "--passphrase"], [b"one", b"two"])
    assert code == 1 and b"passphrases differ" in text and not (tmp_path / "u.key").exists()


@pytest.mark.parametrize("n, r, p", [(2**22, 8, 1), (2**15, 128, 1), (2**15, 8, 16), (2**22, 1, 1)])
def test_scrypt_cost_beyond_the_cap_is_refused_before_deriving(sealed: Path, n: int, r: int, p: int) -> None:
    """A crafted key file cannot make encmc allocate gigabytes: 128 n r <= 256 MiB and p <= 4."""
    data = json.loads(sealed.read_text())
    data["s_sealed"].update(n=n, r=r, p=p)
    sealed.write_text(json.dumps(data))
    with pytest.raises(KeyFileError, match="beyond what encmc accepts"):
        keyfiles.load_secret_key(sealed, passphrase=lambda: b"correct horse")


def test_the_scrypt_cap_admits_the_default_cost() -> None:
    from encmc_cli.crypto import keyseal

    assert 128 * keyseal.SCRYPT_N * keyseal.SCRYPT_R <= keyseal.SCRYPT_MAX_MEMORY
    assert keyseal.SCRYPT_P <= keyseal.SCRYPT_MAX_P


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs root to give a file away")
def test_secret_key_owned_by_another_user_is_refused(tmp_path: Path, sk128) -> None:
    """As OpenSSH: a private key file of someone else's, even with mode 0600, is not used."""
    _, key = keyfiles.save_key_pair(sk128, tmp_path / "k")
    os.chown(key, 65534, 65534)
    with pytest.raises(KeyFileError, match="owned by another user"):
        keyfiles.load_secret_key(key)


def test_signing_trusted_and_passphrase_files_are_read_like_key_files(tmp_path: Path) -> None:
    """A FIFO given as a signing key, a trusted key or a passphrase file is refused, not read (it would block);
    a signing key that others can read is refused, as a secret key is."""
    assert run_encmc("signkey", "--out", str(tmp_path / "alice")).returncode == 0
    assert run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "k")).returncode == 0
    assert run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.1", "--out",
                     str(tmp_path / "a.h5")).returncode == 0
    os.mkfifo(tmp_path / "fifo")
    fifo = str(tmp_path / "fifo")
    assert_one_line_error(run_encmc("scale", str(tmp_path / "a.h5"), "--alpha", "2", "--out", str(tmp_path / "b.h5"),
                                    "--sign-key", fifo, timeout=60), "not a regular file")
    assert_one_line_error(run_encmc("inspect", str(tmp_path / "a.h5"), "--trust", fifo, timeout=60),
                          "not a regular file")
    assert_one_line_error(run_encmc("keygen", "--bits", "128", "--out", str(tmp_path / "s"), "--passphrase-file",
                                    fifo, timeout=60), "not a regular file")
    (tmp_path / "alice.sign").chmod(0o644)
    assert_one_line_error(run_encmc("scale", str(tmp_path / "a.h5"), "--alpha", "2", "--out", str(tmp_path / "b.h5"),
                                    "--sign-key", str(tmp_path / "alice.sign")), "readable by others")
    assert not (tmp_path / "b.h5").exists()


def test_signkey_out_with_the_suffix_names_the_prefix(tmp_path: Path) -> None:
    """--out alice.sign wrote alice.sign.sign (keygen's --out k.key means k): the suffix is the prefix's."""
    from encmc_cli.memory.provenance import generate_signing_key

    for given in ("alice.sign", "bob.sign.pub", "carol"):
        key, pub = generate_signing_key(tmp_path / given, force=False)
        stem = given.split(".")[0]
        assert (key.name, pub.name) == (f"{stem}.sign", f"{stem}.sign.pub")


def _sealed_with(s: int, passphrase: bytes, fingerprint: str, n: int, r: int, p: int) -> dict:
    """A sealed s made here with pyca/cryptography directly (not with keyseal.seal), at any scrypt cost."""
    from cryptography.hazmat.primitives.ciphers.aead import AESGCM
    from cryptography.hazmat.primitives.kdf.scrypt import Scrypt

    salt, nonce = bytes(range(16)), bytes(range(12))
    kek = Scrypt(salt=salt, length=32, n=n, r=r, p=p).derive(passphrase)
    box = AESGCM(kek).encrypt(nonce, s.to_bytes((s.bit_length() + 7) // 8, "big"), fingerprint.encode())
    return {"kdf": "scrypt", "salt": salt.hex(), "n": n, "r": r, "p": p, "cipher": "aes-256-gcm",
            "nonce": nonce.hex(), "ciphertext": box.hex()}


@pytest.mark.parametrize("n, r, p", [(2, 1, 1), (4, 1, 4), (2**18, 8, 1), (2**15, 1, 1)])
# (2**18, 8, 1): 128 n r = 256 MiB; (2**15, 1, 1): the largest n for r = 1 (n < 2^(16 r))
def test_scrypt_costs_at_the_caps_edges_are_taken(n: int, r: int, p: int) -> None:
    from encmc_cli.crypto import keyseal

    sealed = _sealed_with(12345, b"pw", "f" * 64, n, r, p)
    assert keyseal.unseal(sealed, b"pw", "f" * 64, "k.key") == 12345


@pytest.mark.parametrize("n, r, p", [(1, 1, 1), (0, 1, 1), (3, 1, 1), (6, 1, 1), (2, 0, 1), (2, 1, 0), (2, 1, 5),
                                     (2**18, 9, 1), (2**19, 8, 1), (1024, 2049, 1), (2**16, 1, 1), (2**17, 1, 1)])
# (1024, 2049, 1): 128 n r just over; (2**16, 1, 1): n = 2^(16 r), within the memory cap, which OpenSSL refuses
def test_scrypt_costs_just_beyond_the_caps_edges_are_refused(n: int, r: int, p: int) -> None:
    from encmc_cli.crypto import keyseal

    sealed = {"kdf": "scrypt", "salt": "00" * 16, "n": n, "r": r, "p": p, "cipher": "aes-256-gcm",
              "nonce": "00" * 12, "ciphertext": "00" * 32}
    with pytest.raises(KeyFileError, match=f"k.key: scrypt parameters n={n}, r={r}, p={p} are beyond what encmc "
                                           "accepts \\(n a power of two below 2\\^\\(16 r\\), 128 n r <= 256 MiB, "
                                           "p <= 4\\)"):
        keyseal.unseal(sealed, b"pw", "f" * 64, "k.key")


@pytest.mark.parametrize("s", [2, 255, 256, 2**16 + 1, 2**224 - 1, 2**2047 + 3])
def test_seal_stores_the_documented_cost_and_gives_s_back_at_every_byte_length(s: int) -> None:
    from encmc_cli.crypto import keyseal

    sealed = keyseal.seal(s, b"pw", "f" * 64)
    assert {k: sealed[k] for k in ("kdf", "n", "r", "p", "cipher")} == {"kdf": "scrypt", "n": 2**15, "r": 8, "p": 1,
                                                                        "cipher": "aes-256-gcm"}
    assert len(bytes.fromhex(sealed["salt"])) == 16 and len(bytes.fromhex(sealed["nonce"])) == 12
    assert keyseal.unseal(sealed, b"pw", "f" * 64, "k.key") == s
    with pytest.raises(KeyFileError, match="k.key: wrong passphrase"):
        keyseal.unseal(sealed, b"pw", "e" * 64, "k.key")  # another key's fingerprint: the AEAD's data differs


def test_an_existing_key_is_sealed_changed_and_unsealed_without_becoming_another_key(tmp_path: Path) -> None:
    """encmc seal / unseal rewrite only s's form: the public file, the fingerprint (and so every archive of the
    key) stay; the file stays 0600; a wrong current passphrase changes nothing."""
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=tmp_path).returncode == 0
    public, before = (tmp_path / "k.pub").read_bytes(), keyfiles.load_secret_key(tmp_path / "k.key")
    (tmp_path / "p1").write_text("first horse\n")
    (tmp_path / "p2").write_text("second horse\n")
    proc = run_encmc("seal", "k.key", "--passphrase-file", "p1", "--json", cwd=tmp_path)
    assert proc.returncode == 0 and json.loads(proc.stdout) == {"secret_key": "k.key", "passphrase_protected": True}
    data = json.loads((tmp_path / "k.key").read_text())
    assert "s" not in data and "s_sealed" in data and (tmp_path / "k.key").stat().st_mode & 0o777 == 0o600
    assert keyfiles.load_secret_key(tmp_path / "k.key", lambda: b"first horse").s == before.s
    sealed_once = (tmp_path / "k.key").read_bytes()
    assert_one_line_error(run_encmc("seal", "k.key", "--passphrase-file", "p2", "--current-passphrase-file", "p2",
                                    cwd=tmp_path), "wrong passphrase")
    assert (tmp_path / "k.key").read_bytes() == sealed_once
    assert run_encmc("seal", "k.key", "--passphrase-file", "p2", "--current-passphrase-file", "p1",
                     cwd=tmp_path).returncode == 0
    assert keyfiles.load_secret_key(tmp_path / "k.key", lambda: b"second horse").s == before.s
    assert run_encmc("unseal", "k.key", "--passphrase-file", "p2", cwd=tmp_path).returncode == 0
    assert keyfiles.load_secret_key(tmp_path / "k.key").s == before.s and "s" in json.loads(
        (tmp_path / "k.key").read_text())
    assert (tmp_path / "k.pub").read_bytes() == public
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.key", "k.pub", "p1", "p2"]  # nothing beside them


def test_keygen_refuses_taken_outputs_before_asking_for_a_passphrase(tmp_path: Path) -> None:
    """The passphrase is asked for only once the outputs are known to be free: with no terminal and no file, a
    taken name is what the one line says (not the missing passphrase)."""
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=tmp_path).returncode == 0
    proc = run_encmc("keygen", "--bits", "128", "--out", "k", "--passphrase", cwd=tmp_path,
                     env={"ENCMC_PASSPHRASE_FILE": ""})
    assert_one_line_error(proc, "k.key already exists")
    with pytest.raises(KeyFileError, match="already exists"):
        keyfiles.save_key_pair(secret.generate(128), tmp_path / "k", passphrase=lambda: pytest.fail("asked"))


_LOW_MEMORY = """
import resource, sys
from encmc_cli.crypto import keyseal
from encmc_cli.errors import KeyFileError
size = int(next(line for line in open("/proc/self/status") if line.startswith("VmSize")).split()[1]) * 1024
resource.setrlimit(resource.RLIMIT_AS, (size + (64 << 20), size + (64 << 20)))  # 64 MiB more than now
sealed = {"kdf": "scrypt", "cipher": "aes-256-gcm", "n": 1 << 17, "r": 8, "p": 1, "salt": "00" * 16,
          "nonce": "00" * 12, "ciphertext": "00" * 48}
try:
    keyseal.unseal(sealed, b"passphrase", "fingerprint", "k.key")
except KeyFileError as exc:
    print("\\n".join(exc.template))
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the process's size from /proc")
def test_scrypt_parameters_within_the_bound_but_not_in_memory_now_are_one_key_file_error() -> None:
    """n = 2^17, r = 8 need 128 MiB (within encmc's 256): a process allowed 64 MiB more than it has hears that
    this machine has not that memory now, and how much its parameters need, not a MemoryError."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _LOW_MEMORY], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.splitlines() == [
        "k.key: this machine has not the memory its scrypt parameters need (128 MiB)",
        "free some memory, or re-seal the key with 'encmc seal' on a larger machine"], (proc.stdout, proc.stderr)
