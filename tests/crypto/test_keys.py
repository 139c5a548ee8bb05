"""Key pairs and key files: round trip, permissions, refusal to overwrite, and clear errors for bad files."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import warnings
from pathlib import Path

import gmpy2
import numpy as np
import pytest

from encmc_cli.crypto import groups, keyfiles, public, secret
from encmc_cli.api import keys as api_keys
from encmc_cli.errors import KeyFileError, WeakKeyWarning


@pytest.fixture
def saved(tmp_path: Path, sk128: secret.SecretKey) -> tuple[Path, Path]:
    return keyfiles.save_key_pair(sk128, tmp_path / "k")


def test_round_trip_and_permissions(saved, sk128) -> None:
    pub_path, key_path = saved
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    assert stat.S_IMODE(pub_path.stat().st_mode) == 0o644  # a public key is for sharing
    pk = keyfiles.load_public_key(pub_path)
    sk = keyfiles.load_secret_key(key_path)
    assert pk == sk128.public and sk.s == sk128.s
    assert pk.fingerprint == json.loads(pub_path.read_text())["fingerprint"]
    public = json.loads(pub_path.read_text())
    assert "s" not in public and public["kind"] == "public"
    assert {"format", "version", "group", "p", "q", "g", "h", "fingerprint"} <= set(public)
    assert all(public[n].startswith("0x") for n in ("p", "q", "g", "h"))
    assert json.loads(key_path.read_text())["s"] == hex(sk128.s)


def test_named_group_key_round_trip(tmp_path: Path, sk2048) -> None:
    _, key_path = keyfiles.save_key_pair(sk2048, tmp_path / "k")
    sk = keyfiles.load_secret_key(key_path)
    assert sk.public.group.name == "ffdhe2048" and sk.public.exponent_bits == 225
    assert sk.s.bit_length() <= 225


def test_refuses_to_overwrite_without_force(saved, tmp_path: Path, sk128) -> None:
    pub_path, key_path = saved
    before = key_path.read_bytes()
    other = secret.generate(128)
    with pytest.raises(KeyFileError, match="already exists"):
        keyfiles.save_key_pair(other, tmp_path / "k")
    assert key_path.read_bytes() == before
    keyfiles.save_key_pair(other, tmp_path / "k", force=True)
    assert keyfiles.load_secret_key(key_path).s == other.s
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    assert not list(tmp_path.glob(".*.tmp"))


def test_fingerprint_depends_on_every_public_integer(sk128) -> None:
    pk = sk128.public
    altered = public.PublicKey(pk.group, pk.h * 4 % pk.group.p, pk.exponent_bits)
    assert altered.fingerprint != pk.fingerprint and len(pk.fingerprint) == 64


def _rewrite(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    for name, value in changes.items():
        if value is None:
            data.pop(name, None)
        else:
            data[name] = value
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"format": "other"}, "not an encmc key file"),
        ({"version": 2}, "version 2"),
        ({"h": None}, "field 'h' is missing"),
        ({"g": "12"}, "field 'g' is missing or not a hex string"),
        ({"p": "0xzz"}, "field 'p' is not valid hex"),
        ({"group": "ffdhe2048"}, "not the prime of group ffdhe2048"),
        ({"group": None}, "field 'group' is missing"),
        ({"q": "0x5"}, "q is not (p - 1) / 2"),
        ({"fingerprint": "0" * 64}, "fingerprint does not match"),
        ({"exponent_bits": 3}, "exponent_bits"),
        ({"kind": "other"}, "field 'kind'"),
    ],
)
def test_bad_public_fields_fail_clearly(saved, changes, message) -> None:
    pub_path, _ = saved
    _rewrite(pub_path, **changes)
    with pytest.raises(KeyFileError) as info:
        keyfiles.load_public_key(pub_path)
    assert message in str(info.value) and str(pub_path) in str(info.value)


def test_h_outside_subgroup_fails(saved, sk128) -> None:
    pub_path, _ = saved
    p = sk128.public.group.p
    _rewrite(pub_path, h=hex(p - sk128.public.h))  # -h: a non-residue
    with pytest.raises(KeyFileError, match="h is not in the quadratic-residue subgroup"):
        keyfiles.load_public_key(pub_path)
    # h = 1 = g^0 is in the subgroup but is no key (every "encryption" would be m itself in c2); 4 = 2^2 is one
    fields = public.public_fields(sk128.public)
    with pytest.raises(KeyFileError, match="h is not in the quadratic-residue subgroup"):
        public.public_key_from_fields({**fields, "h": "0x1", "fingerprint": None}, "k.pub")
    with pytest.raises(KeyFileError, match="the fingerprint does not match the key"):  # past the h check
        public.public_key_from_fields({**fields, "h": "0x4"}, "k.pub")


def test_non_safe_prime_fails(saved) -> None:
    pub_path, _ = saved
    _rewrite(pub_path, p=hex(2**127 - 1), q=hex((2**127 - 2) // 2))
    with pytest.raises(KeyFileError, match="safe prime") as info:
        keyfiles.load_public_key(pub_path)
    # the file named before the group's own words, and the group's own fix after them
    what, fix = info.value.template
    assert what.startswith(f"{pub_path}: ") and "safe prime" in what and fix == "regenerate the key with 'encmc keygen'"


def test_secret_that_does_not_match_h_fails(saved, sk128) -> None:
    _, key_path = saved
    _rewrite(key_path, s=hex(sk128.s + 1))
    with pytest.raises(KeyFileError, match="h != g\\^s"):
        keyfiles.load_secret_key(key_path)
    _rewrite(key_path, s=hex(sk128.public.group.q + 5))
    with pytest.raises(KeyFileError, match="s is out of range"):
        keyfiles.load_secret_key(key_path)


def test_public_key_where_secret_is_needed(saved) -> None:
    pub_path, _ = saved
    with pytest.raises(KeyFileError, match="is a public key"):
        keyfiles.load_secret_key(pub_path)


@pytest.mark.parametrize("content", [b"", b"not json", b"\xff\xfe", b"[1, 2]", b'{"format": "encmc-key"'])
def test_garbage_files_fail_clearly(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.key"
    path.write_bytes(content)
    with pytest.raises(KeyFileError) as info:
        keyfiles.load_secret_key(path)
    assert str(path) in str(info.value)


def test_missing_file_and_folder(tmp_path: Path, sk128) -> None:
    with pytest.raises(KeyFileError, match="does not exist"):
        keyfiles.load_public_key(tmp_path / "none.pub")
    with pytest.raises(KeyFileError, match="does not exist"):
        keyfiles.save_key_pair(sk128, tmp_path / "no" / "such" / "k")


def test_key_paths_accepts_either_suffix(tmp_path: Path) -> None:
    expected = (tmp_path / "a.pub", tmp_path / "a.key")
    assert keyfiles.key_paths(tmp_path / "a") == expected
    assert keyfiles.key_paths(tmp_path / "a.key") == expected
    assert keyfiles.key_paths(tmp_path / "a.pub") == expected


def test_short_exponent_choice_follows_rfc7919_and_sp800_56a(sk128) -> None:
    """The larger of RFC 7919 appendix A's recommended length and twice SP 800-56A's security strength."""
    assert public.short_exponent_bits(sk128.public.group) == sk128.public.group.q.bit_length()
    for name, bits in (("ffdhe2048", 225), ("ffdhe3072", 275), ("ffdhe4096", 325)):
        assert secret.generate(int(name[5:]), name).public.exponent_bits == bits
    full = secret.generate(2048, short_exponents=False)
    assert full.public.exponent_bits == 2047
    assert gmpy2.powmod(full.public.group.g, full.s, full.public.group.p) == full.public.h


def test_resolve_key_file_takes_a_path_or_a_prefix(saved) -> None:
    pub_path, key_path = saved
    prefix = key_path.with_suffix("")
    assert keyfiles.resolve_key_file(prefix, ".key") == key_path
    assert keyfiles.resolve_key_file(pub_path, ".key") == pub_path  # named explicitly: loading then says why not
    assert keyfiles.resolve_key_file(prefix.with_name("nothing"), ".key") == prefix.with_name("nothing")


def test_secret_exponent_stays_out_of_every_printed_form(sk128) -> None:
    """repr, str and the pretty printers that hypothesis and IPython use (a failing test prints its fixtures)."""
    from hypothesis.vendor.pretty import pretty

    s = str(int(sk128.s))
    for text in (repr(sk128), str(sk128), pretty(sk128), pretty({"key": sk128})):
        assert s not in text and "fingerprint" in text


def test_key_files_of_encmc_0_1_with_224_bit_exponents_still_load(tmp_path: Path) -> None:
    """encmc 0.1 wrote ffdhe2048 keys with 224-bit exponents; they load (and keep their recorded length)."""
    group = secret.generate(2048).public.group
    s = gmpy2.mpz(2**223 + 12345)
    old = secret.SecretKey(public.PublicKey(group, gmpy2.powmod(group.g, s, group.p), 224), s)
    keyfiles.save_key_pair(old, tmp_path / "old")
    assert json.loads((tmp_path / "old.key").read_text())["exponent_bits"] == 224
    loaded = keyfiles.load_secret_key(tmp_path / "old.key")
    assert loaded.public.exponent_bits == 224 and loaded.s == s


def test_encryption_randomness_has_no_forced_bit(sk2048) -> None:
    """r is uniform in [1, 2^225): about half of the draws are even (``| 1`` made every r odd)."""
    draws = [sk2048.public.random_exponent() for _ in range(400)]
    assert all(1 <= r < 2**sk2048.public.exponent_bits for r in draws)
    assert 120 < sum(r % 2 == 0 for r in draws) < 280
    assert max(r.bit_length() for r in draws) == sk2048.public.exponent_bits


def test_a_short_recorded_exponent_length_does_not_shorten_the_randomness(sk2048) -> None:
    """A 0.1 key file (224 bits), or an archive that claims fewer bits, still gets r of today's length."""
    short = public.PublicKey(sk2048.public.group, sk2048.public.h, 224)
    assert short.randomness_bits == 225
    assert max(short.random_exponent().bit_length() for _ in range(200)) == 225


@pytest.mark.parametrize("short", [True, False], ids=["short", "full"])
def test_the_secret_exponent_reaches_its_declared_length(short: bool) -> None:
    """s is uniform below 2^exponent_bits (and below q): over 48 keys its top bit is set in about half, and its
    length reaches exponent_bits (a key drawn with fewer bits, say half, would never get there)."""
    keys = [secret.generate(2048, short_exponents=short) for _ in range(48)]
    bits = keys[0].public.exponent_bits
    assert bits == (225 if short else 2047)
    lengths = [int(k.s).bit_length() for k in keys]
    assert max(lengths) == bits and all(1 < k.s < k.public.group.q for k in keys)
    assert 8 < sum(length == bits for length in lengths) < 40
    assert len({int(k.s) for k in keys}) == 48
    for k in keys[:4]:
        assert gmpy2.powmod(k.public.group.g, k.s, k.public.group.p) == k.public.h


@pytest.mark.parametrize("bits", [2048, 3072, 4096])
def test_the_standard_sizes_take_their_rfc7919_group(bits: int) -> None:
    """2048, 3072 and 4096 bits are ffdhe2048/3072/4096 (a fresh prime of that size would take minutes)."""
    key = secret.generate(bits)
    assert key.public.group.name == f"ffdhe{bits}" and key.public.group.bits == bits
    assert key.public.group.p == groups.named_group(f"ffdhe{bits}").p


def test_a_secret_key_prints_as_its_fingerprints_first_16_digits(sk128) -> None:
    assert repr(sk128) == f"SecretKey(fingerprint={sk128.public.fingerprint[:16]}…)"


def test_the_secret_exponent_is_checked_at_its_range_and_length_edges(sk2048) -> None:
    """from_exponent takes 1 < s < q with at most exponent_bits bits (and h = g^s); each edge, both sides."""
    group, bits = sk2048.public.group, sk2048.public.exponent_bits

    def key(s: int, exponent_bits: int = bits) -> secret.SecretKey:
        s = gmpy2.mpz(s)
        h = gmpy2.powmod(group.g, s, group.p)
        return secret.SecretKey.from_exponent(public.PublicKey(group, h, exponent_bits), s, "k.key")

    assert key(2).s == 2 and key(2**bits - 1).s == 2**bits - 1
    for s in (1, 0, 2**bits):
        with pytest.raises(KeyFileError, match="k.key: s is out of range"):
            key(s)
    full = int(group.q.bit_length())
    assert key(group.q - 1, full).s == group.q - 1
    with pytest.raises(KeyFileError, match="s is out of range"):
        key(group.q, full)


def test_encryption_randomness_is_drawn_below_q_or_below_its_short_length(sk128, monkeypatch) -> None:
    """r is uniform in [1, q) where the key's exponents are full length (q's own length: the 128-bit keys), and
    in [1, 2^225) for a 2048-bit key's short ones: the bound handed to the system's randomness (r = draw + 1)."""
    bounds = []
    monkeypatch.setattr(public.secrets, "randbelow", lambda n: bounds.append(n) or n - 1)
    full, short = sk128.public, secret.generate(2048, "ffdhe2048").public
    assert full.randomness_bits == full.group.q.bit_length() and short.randomness_bits == 225
    assert full.random_exponent() == full.group.q - 1 and full.random_exponents(2) == [int(full.group.q) - 1] * 2
    assert short.random_exponent() == 2**225 - 1
    assert bounds == [int(full.group.q) - 1] * 3 + [2**225 - 1]


def test_key_generation_draws_again_until_1_lt_s_lt_q(monkeypatch) -> None:
    """s = 0 or 1 (or q and beyond) would be a key that hides nothing: such draws are thrown away, and the first
    draw inside (1, q) is the key, 2 included."""
    q = groups.named_group("ffdhe2048").q
    draws = iter([0, 1, int(q), 2, 3])
    monkeypatch.setattr(secret.secrets, "randbits", lambda bits: next(draws))
    sk = secret.generate(2048, short_exponents=False)
    assert sk.s == 2 and sk.public.h == gmpy2.powmod(sk.public.group.g, 2, sk.public.group.p)


def test_a_secret_key_cannot_be_altered_once_made(sk128) -> None:
    """A key object is shared by the plant side's parts (its decryptor, its Dec+ hints): none may swap s."""
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        sk128.s = gmpy2.mpz(2)  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        sk128.public = sk128.public  # type: ignore[misc]



def test_a_write_error_that_is_not_the_storages_is_one_key_file_error(tmp_path: Path, sk128, monkeypatch) -> None:
    # A file system without hard links (vfat, some SMB and FUSE mounts) refuses the no-clobber publish with EPERM:
    # no full disk, so atomic_outputs passes the OSError on; it must still end as one error naming the key files.
    def no_hard_links(src, dst, *args, **kwargs):
        raise PermissionError(errno.EPERM, "Operation not permitted")
    monkeypatch.setattr(os, "link", no_hard_links)
    with pytest.raises(KeyFileError) as info:
        keyfiles.save_key_pair(sk128, tmp_path / "k")
    assert info.value.what == f"cannot write key files at {tmp_path / 'k'}: Operation not permitted"
    assert info.value.fix == "check the folder"
    assert list(tmp_path.iterdir()) == []  # no temporary file, no half pair


def test_fields_read_as_numpy_integers_give_the_same_key(sk128) -> None:
    # h5py hands attributes back as numpy scalars: a key built from them is the key, its lengths plain ints
    fields = public.public_fields(sk128.public)
    fields["exponent_bits"], fields["bits"] = np.int64(fields["exponent_bits"]), np.int64(fields["bits"])
    pk = public.public_key_from_fields(fields, "an archive /key")
    assert pk == sk128.public and type(pk.exponent_bits) is int
    for bad in (np.int64(1), np.int64(sk128.public.group.q.bit_length() + 1)):
        with pytest.raises(KeyFileError, match="'exponent_bits' is missing or out of range"):
            public.public_key_from_fields({**fields, "exponent_bits": bad}, "an archive /key")
    with pytest.raises(KeyFileError, match="field 'bits' does not match p"):
        public.public_key_from_fields({**fields, "bits": np.int64(127)}, "an archive /key")


def test_a_key_file_is_format_encmc_key_version_1(saved, sk128, tmp_path: Path) -> None:
    """The key file format as documented (docs: key files): a reader of version 1 files, encmc's or another's,
    reads these; a file of another version is refused, not misread."""
    pub_path, key_path = saved
    for path, kind in ((pub_path, "public"), (key_path, "secret")):
        data = json.loads(path.read_text())
        assert (data["format"], data["version"], data["kind"]) == ("encmc-key", 1, kind)
    data = json.loads(pub_path.read_text())
    other = tmp_path / "v0.pub"
    other.write_text(json.dumps({**data, "version": 0}))
    with pytest.raises(KeyFileError, match="has key format version 0; this encmc reads version 1"):
        keyfiles.load_public_key(other)


#: RFC 2409 section 6.2, the 1024-bit MODP group's prime (a safe prime: group_from_integers checks it)
_RFC2409_1024 = int(
    "FFFFFFFFFFFFFFFFC90FDAA22168C234C4C6628B80DC1CD129024E088A67CC74020BBEA63B139B22514A08798E3404DD"
    "EF9519B3CD3A431B302B0A6DF25F14374FE1356D6D51C245E485B576625E7EC6F44C42E9A637ED6B0BFF5CB6F406B7ED"
    "EE386BFB5A899FA5AE9F24117C4B1FE649286651ECE65381FFFFFFFFFFFFFFFF", 16)


def test_from_1024_bits_exponents_are_short_below_they_are_full() -> None:
    """1024 bits is the first size with a security level (80 bits, SP 800-57): exponents of twice that, 160 bits;
    below it the full length of q (there is no security to keep them short for)."""
    group = groups.group_from_integers("fresh", _RFC2409_1024, 4)
    assert group.bits == 1024 and public.security_level(1024) == 80 and public.security_level(1023) == 0
    assert public.short_exponent_bits(group) == 160
    assert public.legacy_exponent_bits(group) == 160


def test_an_exponent_length_below_encmc_0_1s_is_refused(sk2048) -> None:
    """ffdhe2048: 224 bits (encmc 0.1's length, 2 x 112) is the least a key file may record; 223 is refused."""
    assert public.legacy_exponent_bits(sk2048.public.group) == 224
    fields = public.public_fields(sk2048.public)
    assert public.public_key_from_fields({**fields, "exponent_bits": 224}, "k.pub").exponent_bits == 224
    with pytest.raises(KeyFileError, match="'exponent_bits' is missing or out of range"):
        public.public_key_from_fields({**fields, "exponent_bits": 223}, "k.pub")


@pytest.mark.parametrize("which", ["short", "full"])
def test_the_randomness_spans_exactly_1_to_its_limit(sk128, sk2048, monkeypatch, which: str) -> None:
    """r is in [1, 2^bits) (or [1, q) at full length): at the CSPRNG's two extremes (the operating system's
    randomness is the boundary made to answer them), r is 1 and the limit minus 1, never 0 and never the limit
    (r = q would make c1 = 1 and c2 = m)."""
    pk = sk2048.public if which == "short" else sk128.public
    limit = 1 << pk.randomness_bits if which == "short" else int(pk.group.q)
    for extreme, expected in ((lambda n: 0, 1), (lambda n: n - 1, limit - 1)):
        monkeypatch.setattr(public.secrets, "randbelow", extreme)
        assert pk.random_exponent() == expected and pk.random_exponents(3) == [expected] * 3


def test_each_size_takes_the_larger_of_rfc7919_and_twice_sp800_56a() -> None:
    """By size: RFC 7919's lengths (225, 275, 325, 375, 400) are each at least twice SP 800-56A's strength, so
    they are what a group of that size gets. The lengths depend on the size alone: groups of 6144 and 8192 bits
    (no named group here, and slow to generate) are given as their sizes, p = 2^(bits-1) + 1."""
    for bits, expected in ((2048, 225), (3072, 275), (4096, 325), (6144, 375), (8192, 400),
                           # a bit either side of each size: the tier below, or the size's own
                           (2047, 160), (2049, 225), (3071, 225), (3073, 275), (4095, 275), (4097, 325),
                           (6143, 325), (6145, 375), (7679, 375),
                           # from 7680 bits SP 800-57's 192-bit level (twice: 384) passes RFC 7919's 375
                           (7680, 384), (8191, 384), (8193, 400)):
        p = gmpy2.mpz(2) ** (bits - 1) + 1
        assert public.short_exponent_bits(groups.Group(name="fresh", p=p, q=(p - 1) // 2, g=gmpy2.mpz(4))) == \
            expected, bits
    for bits in (2048, 3072, 4096):
        assert public.short_exponent_bits(groups.named_group(f"ffdhe{bits}")) == {2048: 225, 3072: 275, 4096: 325}[bits]


def test_the_security_levels_of_sp800_57_at_each_threshold() -> None:
    """NIST SP 800-57 part 1, table 2: the level from each modulus size on, and the one below it just before."""
    for bits, level in ((1023, 0), (1024, 80), (2047, 80), (2048, 112), (3071, 112), (3072, 128), (7679, 128),
                        (7680, 192), (15359, 192), (15360, 256), (30000, 256)):
        assert public.security_level(bits) == level, bits
    # from 15360 bits the 256-bit level decides the length: 512 bits, past RFC 7919's 400
    for bits, expected in ((15359, 400), (15360, 512)):
        p = gmpy2.mpz(2) ** (bits - 1) + 1
        assert public.short_exponent_bits(groups.Group(name="fresh", p=p, q=(p - 1) // 2, g=gmpy2.mpz(4))) == \
            expected, bits


def test_a_key_below_2048_bits_warns_and_2048_does_not() -> None:
    """SP 800-57's 112-bit level starts at 2048 bits: anything smaller is for reproducing the paper, loudly."""
    assert public.SECURE_BITS == 2048
    with pytest.warns(WeakKeyWarning, match="a 2047-bit key is breakable and is for reproducing the paper only; use "
                                            "bits 2048 or more for anything real"):
        api_keys.warn_if_weak(2047)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        api_keys.warn_if_weak(2048)


@pytest.mark.parametrize("value", ["225", None, 225.0, [225]])
def test_an_exponent_length_that_is_not_an_integer_is_refused(sk2048, value) -> None:
    fields = public.public_fields(sk2048.public)
    with pytest.raises(KeyFileError, match="'exponent_bits' is missing or out of range"):
        public.public_key_from_fields({**fields, "exponent_bits": value}, "k.pub")


def test_below_1024_bits_the_exponents_are_the_full_length_of_q() -> None:
    for bits in (1023, 512, 128):
        p = gmpy2.mpz(2) ** (bits - 1) + 1
        group = groups.Group(name="fresh", p=p, q=(p - 1) // 2, g=gmpy2.mpz(4))
        assert public.short_exponent_bits(group) == public.legacy_exponent_bits(group) == bits - 1, bits


def test_the_fingerprint_is_sha256_of_the_length_prefixed_minimal_big_endian_p_g_h(sk128) -> None:
    """The fingerprint's encoding, computed here from its description (a 4-byte length, then the integer's
    minimal big-endian bytes), for values h of every bit length modulo 8 (where a byte count rounds)."""
    group = sk128.public.group
    seen = set()
    # a power of g has bit length |p| - k with probability about 2^-(k+1): 20000 of them hold every class modulo 8
    # (the rarest, k = 7, is then missed with probability about e^-78; the 400 taken before could miss one, as a
    # fresh clone's run with a fresh 128-bit p did)
    for s in range(2, 20000):
        if len(seen) == 8:
            break
        h = gmpy2.powmod(group.g, s, group.p)
        if h.bit_length() % 8 in seen:
            continue
        seen.add(h.bit_length() % 8)
        digest = hashlib.sha256(b"encmc-public-key-v1")
        for x in (int(group.p), int(group.g), int(h)):
            raw = x.to_bytes(-(-x.bit_length() // 8), "big")
            digest.update(len(raw).to_bytes(4, "big") + raw)
        assert public.PublicKey(group, h, 127).fingerprint == digest.hexdigest()
    assert seen == set(range(8))
