"""Every check a frame passes before a service uses it (net/protocol.py, PROTOCOL.md), each at its edge: the
header's parts, the JSON part's and the body's sizes, typed fields, number lists, the key's size and the rows.
Each refusal is a ProtocolError with its code, and the session and step of a header that could be read."""

from __future__ import annotations

import json

import numpy as np
import pytest

from encmc_cli.net import protocol
from encmc_cli.net.protocol import (HEADER, MAGIC, MAX_KEY_BITS, MAX_META, NO_SESSION, VERSION, Kind, Message,
                                    ProtocolError, decode, finite, need, numbers, rows_of)

SESSION = bytes(range(16))


def _frames(magic: bytes = MAGIC, version: int = VERSION, kind: int = int(Kind.STEP), reserved: int = 0,
            meta: bytes = b"", body: bytes = b"", step: int = 7) -> list[bytes]:
    return [HEADER.pack(magic, version, kind, reserved, SESSION, step), meta, body]


def test_a_message_survives_its_frames_unchanged() -> None:
    sent = Message(Kind.PUT, SESSION, 2**64 - 1, {"name": "a", "rows": [1, 2.5]}, b"\x00\x01")
    got = decode(sent.frames(), 2)
    assert (got.kind, got.session, got.step, got.meta) == (Kind.PUT, SESSION, 2**64 - 1, {"name": "a", "rows": [1, 2.5]})
    assert bytes(got.body) == b"\x00\x01"
    assert Message(Kind.LIST).frames()[1] == b""  # no fields: an empty JSON part
    assert decode(Message(Kind.LIST).frames(), 0).meta == {}


@pytest.mark.parametrize("frames, message", [
    (_frames()[:2], "a message has 3 frames, this one 2"),
    (_frames() + [b""], "a message has 3 frames, this one 4"),
    ([HEADER.pack(MAGIC, VERSION, 3, 0, SESSION, 7)[:-1], b"", b""], "a header has 32 bytes, this one 31"),
    ([HEADER.pack(MAGIC, VERSION, 3, 0, SESSION, 7) + b"\0", b"", b""], "a header has 32 bytes, this one 33"),
    (_frames(magic=b"EMCQ"), "bad magic"),
])
def test_frames_without_a_readable_header_are_malformed_with_no_session(frames, message: str) -> None:
    with pytest.raises(ProtocolError, match=message) as refused:
        decode(frames, 100)
    assert refused.value.code == "malformed" and refused.value.session == NO_SESSION and refused.value.step == 0


@pytest.mark.parametrize("frames, code, message", [
    (_frames(version=VERSION + 1), "version", f"protocol version {VERSION + 1}; this encmc speaks version {VERSION}"),
    (_frames(version=VERSION - 1), "version", "protocol version"),
    (_frames(kind=7), "malformed", "unknown message type 7"),
    (_frames(kind=0), "malformed", "unknown message type 0"),
    (_frames(reserved=1), "malformed", "reserved header bits are set"),
    (_frames(reserved=0x8000), "malformed", "reserved header bits are set"),
    (_frames(meta=b"[1, 2]"), "malformed", "the JSON part is not an object"),
    (_frames(meta=b"{"), "malformed", "not valid JSON"),
    (_frames(meta=b'{"x": NaN}'), "malformed", "not valid JSON"),
    (_frames(meta=b'{"x": Infinity}'), "malformed", "not valid JSON"),
    (_frames(meta=b"\xff\xfe"), "malformed", "not valid JSON"),
    (_frames(meta=b"[" * 100000 + b"]" * 100000), "malformed", "not valid JSON"),
])
def test_a_bad_part_after_a_readable_header_names_the_session_and_step(frames, code: str, message: str) -> None:
    with pytest.raises(ProtocolError, match=message) as refused:
        decode(frames, 100)
    assert refused.value.code == code and refused.value.session == SESSION and refused.value.step == 7


def test_every_known_type_decodes() -> None:
    for kind in Kind:
        assert decode(_frames(kind=int(kind)), 0).kind is kind


def test_the_json_part_and_the_body_are_taken_up_to_their_bounds_exactly() -> None:
    """PROTOCOL.md: a JSON part of at most 1 MiB; the body within the receiver's limit."""
    assert MAX_META == 1 << 20
    at_limit = json.dumps({"x": "a" * (MAX_META - 9)}).encode()
    assert len(at_limit) == MAX_META
    assert decode(_frames(meta=at_limit, body=b"b" * 10), 10).meta["x"] == "a" * (MAX_META - 9)
    with pytest.raises(ProtocolError, match=f"the JSON part has {MAX_META + 1} bytes \\(at most {MAX_META}\\)"):
        decode(_frames(meta=at_limit[:-1] + b' }'), 10)
    with pytest.raises(ProtocolError, match="the body has 11 bytes \\(at most 10 here\\)"):
        decode(_frames(body=b"b" * 11), 10)


def test_an_error_message_is_cut_to_500_characters() -> None:
    message = protocol.error("busy", "x" * 600, SESSION, 3)
    assert (message.kind, message.session, message.step) == (Kind.ERROR, SESSION, 3)
    assert message.meta == {"code": "busy", "message": "x" * 500}


@pytest.mark.parametrize("value, ok", [
    (0, True), (-1.5, True), (1e308, True), (10**308, True), (True, False), (False, False), (10**400, False),
    (float("nan"), False), (float("inf"), False), ("1", False), (None, False), ([1], False),
])
def test_finite_is_a_json_number_a_float_holds(value, ok: bool) -> None:
    assert finite(value) is ok


def test_need_takes_a_field_of_its_type_and_an_int_of_64_bits() -> None:
    meta = {"n": 3, "x": 2.5, "s": "a", "b": True, "big": (1 << 63) - 1, "low": -(1 << 63), "over": 1 << 63,
            "under": -(1 << 63) - 1, "inf": float("inf"), "d": {}}
    assert need(meta, "n", int) == 3 and need(meta, "x", (int, float)) == 2.5 and need(meta, "s", str) == "a"
    assert need(meta, "b", bool) is True and need(meta, "d", dict) == {}
    assert need(meta, "big", int) == (1 << 63) - 1 and need(meta, "low", int) == -(1 << 63)
    for name, kind in (("over", int), ("under", int), ("b", int), ("b", (int, float)), ("inf", float),
                       ("s", int), ("missing", str), ("n", str)):
        with pytest.raises(ProtocolError, match=f"field '{name}' is missing or not") as refused:
            need(meta, name, kind)
        assert refused.value.code == "malformed"
    with pytest.raises(ProtocolError, match="field 'n' is missing or not a name"):
        need(meta, "n", str, "a name")


def test_numbers_are_a_list_of_so_many_finite_values_within_inclusive_bounds() -> None:
    assert numbers({"v": [0, 1.5, 2]}, "v", 3, 0, 2).tolist() == [0.0, 1.5, 2.0]
    ints = numbers({"v": [0, 5]}, "v", 2, 0, 5, integer=True)
    assert ints.dtype == np.int64 and ints.tolist() == [0, 5]
    for bad in ([0, 1], [0, 1, 2, 3], [-0.5, 1, 2], [0, 1, 2.5], [0, True, 2], [0, float("nan"), 1], [0, "1", 2]):
        with pytest.raises(ProtocolError, match="field 'v' is not a list of 3 numbers in \\[0, 2\\]"):
            numbers({"v": bad}, "v", 3, 0, 2)
    with pytest.raises(ProtocolError, match="is not a list of 2 numbers"):
        numbers({"v": [0, 1.5]}, "v", 2, 0, 5, integer=True)
    with pytest.raises(ProtocolError, match="field 'v' is missing or not a list of 2 numbers"):
        numbers({"v": "0, 1"}, "v", 2)


def test_a_key_longer_than_the_limit_is_refused_before_any_primality_test() -> None:
    """PROTOCOL.md: keys of at most 16384 bits, checked before p is tested for primality."""
    assert MAX_KEY_BITS == 16384
    longest = "0x" + "f" * (MAX_KEY_BITS // 4)
    for p in ("0x" + "f" * (MAX_KEY_BITS // 4 + 1), 5, None):
        with pytest.raises(ProtocolError, match=f"the key's p is missing or longer than {MAX_KEY_BITS} bits") as no:
            protocol.public_key({"public_key": {"p": p}}, "the message")
        assert no.value.code == "refused"
    with pytest.raises(Exception) as checked:  # at the limit: on to the key's own validation (not a safe prime)
        protocol.public_key({"public_key": {"p": longest, "q": "0x1", "g": "0x2", "h": "0x2"}}, "the message")
    assert "longer than" not in str(checked.value)
    with pytest.raises(ProtocolError, match="field 'public_key' is missing or not an object"):
        protocol.public_key({"public_key": "p"}, "the message")


def test_rows_are_exactly_count_ciphertexts_of_two_components() -> None:
    body = bytes(range(24))
    rows = rows_of(body, 3, 4)
    assert rows.shape == (3, 2, 4) and rows[1, 0].tolist() == [8, 9, 10, 11] and rows[2, 1].tolist() == [20, 21, 22, 23]
    for count, w in ((2, 4), (4, 4), (3, 3)):
        with pytest.raises(ProtocolError, match=f"the body has 24 bytes; {count} ciphertexts of {w}-byte components "
                                                f"take {count * 2 * w}"):
            rows_of(body, count, w)


def test_the_message_types_and_error_codes_are_protocol_mds() -> None:
    """The numbers on the wire are the document's: a type renumbered in the code (CHUNK as 23, say) would
    speak another protocol to any other implementation of PROTOCOL.md."""
    import re
    from pathlib import Path

    text = (Path(protocol.__file__).parent / "PROTOCOL.md").read_text()
    table = {int(n): name for n, name in re.findall(r"^\| (\d+) \| ([A-Z]+) \|", text, flags=re.M)}
    assert table == {int(kind): kind.name for kind in Kind}
    codes = re.search(r"ERROR codes: (.*?)\n\n", text, flags=re.S).group(1)
    assert re.findall(r"`([a-z-]+)`", codes) == list(protocol.ERROR_CODES)


def test_an_error_without_a_step_answers_step_0_and_cuts_its_text_at_500_characters() -> None:
    sent = protocol.error("busy", "x" * 600)
    got = decode(sent.frames(), 0)
    assert (got.kind, got.session, got.step) == (Kind.ERROR, NO_SESSION, 0)
    assert got.meta == {"code": "busy", "message": "x" * 500}


def test_numbers_without_bounds_take_any_finite_value_and_no_other() -> None:
    assert numbers({"v": [-1e300, 0, 1e300]}, "v", 3).tolist() == [-1e300, 0.0, 1e300]
    with pytest.raises(ProtocolError, match="field 'v' is not a list of 1 numbers in \\[-inf, inf\\]"):
        numbers({"v": [float("inf")]}, "v", 1)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_a_message_is_never_sent_with_a_number_json_has_no_word_for(value: float) -> None:
    """NaN and the infinities are not JSON: a peer following PROTOCOL.md could not read them, so the sender
    fails before anything leaves."""
    with pytest.raises(ValueError, match="not JSON compliant"):
        Message(Kind.PUT, SESSION, 1, {"session": {"Ts": value}}).frames()


def test_a_message_without_a_session_or_step_sends_zeros() -> None:
    got = decode(Message(Kind.LIST).frames(), 0)
    assert (got.session, got.step, got.meta, bytes(got.body)) == (NO_SESSION, 0, {}, b"")
