"""Mutation fuzzing of the archive reader and the key-file reader: only our clear errors, never a crash."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from encmc_cli.memory import reader
from encmc_cli.crypto import keyfiles
from encmc_cli.errors import ArchiveError, KeyFileError
from encmc_cli.loops.recording import record_session
from encmc_cli.sim.scenarios import get_scenario

CASES = int(os.environ.get("ENCMC_FUZZ_CASES", "800"))  # per test: 1600 in all (ENCMC_FUZZ_CASES for more)
FUZZ = settings(max_examples=CASES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory, sk128) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("fuzz")
    record_session(get_scenario("free").override({"duration": 0.2}), sk128, root / "a.h5")
    pub, key = keyfiles.save_key_pair(sk128, root / "k")
    return {"archive": (root / "a.h5").read_bytes(), "pub": pub.read_bytes(), "key": key.read_bytes()}


mutation = st.one_of(
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 2**31), st.integers(1, 255)), min_size=1,
                                        max_size=8)),
    st.tuples(st.just("truncate"), st.integers(0, 2**31)),
    st.tuples(st.just("splice"), st.integers(0, 2**31), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("zero"), st.integers(0, 2**31), st.integers(1, 4096)),
)


def mutate(data: bytes, m) -> bytes:
    kind = m[0]
    buf = bytearray(data)
    if kind == "flip":
        for position, mask in m[1]:
            buf[position % len(buf)] ^= mask
    elif kind == "truncate":
        buf = buf[: m[1] % len(buf)]
    elif kind == "splice":
        at = m[1] % len(buf)
        buf[at : at + len(m[2])] = m[2]
    else:
        at = m[1] % len(buf)
        buf[at : at + m[2]] = bytes(min(m[2], len(buf) - at))
    return bytes(buf)


@FUZZ
@given(m=mutation)
def test_archive_reader_raises_only_archive_errors(seeds, m) -> None:
    with tempfile.NamedTemporaryFile(suffix=".h5") as f:
        f.write(mutate(seeds["archive"], m))
        f.flush()
        try:
            with reader.open_archive(Path(f.name)) as archive:
                list(archive.chunks("theta"))
        except ArchiveError as exc:
            assert f.name in str(exc)


def _json_value():
    return st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=20)),
                        lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                        max_leaves=6)


@FUZZ
@given(which=st.sampled_from(["pub", "key"]), field=st.sampled_from(
    ["format", "version", "kind", "group", "bits", "p", "q", "g", "h", "s", "exponent_bits", "fingerprint", "x"]),
    value=_json_value(), m=st.one_of(st.none(), mutation))
def test_key_reader_raises_only_key_errors(seeds, which: str, field: str, value, m) -> None:
    data = json.loads(seeds[which])
    data[field] = value
    raw = json.dumps(data).encode()
    if m is not None:
        raw = mutate(raw, m)
    with tempfile.NamedTemporaryFile(suffix=f".{which}") as f:
        f.write(raw)
        f.flush()
        loader = keyfiles.load_secret_key if which == "key" else keyfiles.load_public_key
        try:
            loader(f.name)
        except KeyFileError as exc:
            assert f.name in str(exc)
