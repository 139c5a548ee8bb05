"""α never leaves the client: a scaling on a memory service sends Enc(α), made by the client under the archive's
public key with fresh randomness, and nothing from which α could be read.

The memory here is a recording one: a service on a real ROUTER socket with CURVE on 127.0.0.1 that describes a
real archive (its public key and signals, from the real reader) and keeps every message it receives; the client
is the API's own ``scale`` of an ``encmc://`` address. What the memory received is then read as an adversary
would (every field, every byte), and as the key's holder would (the body decrypts to α).
"""

from __future__ import annotations

import json
import threading

import netkit
import numpy as np
import pytest
from netkit import LOOPBACK, free_port, zkey, zpub

import encmc_cli as encmc
from encmc_cli.crypto.elgamal import CipherArray
from encmc_cli.crypto.public import public_fields
from encmc_cli.errors import EncmcError
from encmc_cli.loops.recording import record_session
from encmc_cli.memory.edits import stored_signals
from encmc_cli.memory.format import from_rows, width
from encmc_cli.memory.reader import open_archive
from encmc_cli.net.protocol import Kind, Message, error
from encmc_cli.net.service import Service
from encmc_cli.net.transport import Server, load_identity
from encmc_cli.crypto.secret import decrypt
from encmc_cli.sim.scenarios import get_scenario

tkeys = netkit.tkeys


class RecordingMemory(Service):
    """Describes ``archive`` as a memory would and keeps every message; refuses every SCALE after keeping it."""

    def __init__(self, server: Server, archive) -> None:  # noqa: ANN001
        super().__init__(server, log=lambda line: None)
        self.received: list[Message] = []
        with open_archive(archive, content=False) as opened:
            self.description = {"name": "a.h5", "public_key": public_fields(opened.public_key),
                                "steps": opened.steps,
                                "signals": [{"name": n, "joint": j, "quantity": q}
                                            for n, (j, q) in stored_signals(opened).items()]}

    def answer(self, route: bytes, owner: bytes, msg: Message) -> Message | None:
        self.received.append(msg)
        if msg.kind == Kind.DESCRIBE:
            return Message(Kind.DESCRIPTION, msg.session, msg.step, self.description)
        return error("failed", "a recording memory scales nothing", msg.session, msg.step)


@pytest.fixture
def recording_memory(tmp_path, tkeys, sk128):  # noqa: ANN001, ANN201
    archive = tmp_path / "a.h5"
    record_session(get_scenario("free").override({"duration": 0.2}), sk128, archive)
    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["memory"])), None, 1 << 22)
    memory = RecordingMemory(server, archive)
    stop = threading.Event()
    thread = threading.Thread(target=memory.serve, args=(stop.is_set,), daemon=True)
    thread.start()
    yield memory, server.endpoint.rsplit(":", 1)[1]
    stop.set()
    thread.join(10)
    server.close()


def _scale_on(memory, port: str, tkeys, alpha) -> Message:  # noqa: ANN001
    """One scaling through the API; the SCALE message the memory received."""
    remote = encmc.Remote(memory_key=zpub(tkeys["memory"]), identity=zkey(tkeys["robot"]))
    with pytest.raises(EncmcError, match="a recording memory scales nothing"):
        encmc.scale(f"encmc://{LOOPBACK}:{port}/a", alpha, out=f"encmc://{LOOPBACK}:{port}/b", remote=remote)
    scales = [m for m in memory.received if m.kind == Kind.SCALE]
    assert len(scales) == 1 and memory.received[-2].kind == Kind.DESCRIBE
    return scales[0]


def test_the_memory_receives_enc_alpha_with_fresh_randomness_never_alpha(recording_memory, tkeys, sk128) -> None:
    memory, port = recording_memory
    first = _scale_on(memory, port, tkeys, (2.5, 0.75))
    # every field the memory reads: names, the public gain and bound, the key's fingerprint; no α, in no form
    assert set(first.meta) == {"source", "out", "in_place", "force", "factors", "fingerprint", "gain",
                               "alpha_bound"}
    text = json.dumps(first.meta)
    for said in ("2.5", "0.75", "2,5", "3/4"):
        assert said not in text, text
    assert first.meta["fingerprint"] == sk128.public.fingerprint
    # the body: one ciphertext row per signal, in the order of "factors", that only the key's holder can read
    pk, w = sk128.public, width(sk128.public)
    names = first.meta["factors"]
    rows = np.frombuffer(bytes(first.body), dtype=np.uint8).reshape(len(names), 2, w)
    c1, c2 = from_rows(rows)
    gain = float(first.meta["gain"])
    values = {n: float(decrypt(sk128, CipherArray(pk.group, [a], [b], (1,), gain, 64.0))[0])
              for n, a, b in zip(names, c1, c2)}
    # α within its encoding (round(α γ_α) moved to the nearest element of G: a few units of 1/γ_α)
    assert values == {"theta": pytest.approx(2.5, abs=1e-5), "tau_ext": pytest.approx(0.75, abs=1e-5)}, values
    encoded = [abs(int(m if m <= pk.group.q else m - pk.group.p)) for m in sk128.decrypt_elements(c1, c2)]
    for value in (*encoded, round(2.5 * gain), round(0.75 * gain)):  # nor any plain encoding of α in the bytes
        assert int(value).to_bytes(w, "big") not in bytes(first.body)
    # fresh randomness: the same α again is other ciphertexts (the memory cannot tell two scalings' α apart)
    memory.received.clear()
    second = _scale_on(memory, port, tkeys, (2.5, 0.75))
    assert second.meta["factors"] == names and bytes(second.body) != bytes(first.body)
    assert set(from_rows(np.frombuffer(bytes(second.body), np.uint8).reshape(len(names), 2, w))[0]).isdisjoint(c1)
