"""The memory service at the edges of its rules (issue 32: survivors of its mutation run): what is just inside a
limit is taken, a scaling by a factor below one, every ACK naming the step it answers."""

from __future__ import annotations

import secrets
import shutil

import netkit
from test_memory_requests import client, memory, stored  # noqa: F401  (its fixtures)
from test_memory_service import _ask, _put, _rows

from encmc_cli.memory.edits import encrypt_alpha, stored_signals
from encmc_cli.memory.reader import open_archive
from encmc_cli.net.memory_client import scale_message
from encmc_cli.net.protocol import Kind, Message
from encmc_cli.roles.plant import decrypt_scalings

tkeys, services = netkit.tkeys, netkit.services


def test_a_put_just_inside_each_signal_rule_is_taken(sk128, memory, client) -> None:  # noqa: F811
    """One signal (a recording has 1 to 16), a description of 4095 characters (under 4096), and descriptions
    without the optional "terms" and "joint" (what clients of encmc 0.2 and 0.3 send)."""
    base = _put(sk128)
    s0, s1 = base.meta["signals"]
    older = [{k: v for k, v in s.items() if k not in ("terms", "joint")} for s in (s0, s1)]
    for what, signals in (("one signal", [s0]), ("a description of 4095", [dict(s0, description="d" * 4095), s1]),
                          ("no terms, no joint", older)):
        put = Message(Kind.PUT, secrets.token_bytes(16), 0, {**base.meta, "name": "edge", "signals": signals})
        reply = _ask(client, put)
        assert reply.kind == Kind.ACK, (what, reply.meta)
        assert _ask(client, Message(Kind.ABORT, put.session, 1)).kind == Kind.ACK
    assert list(memory.root.iterdir()) == []


def test_every_ack_names_the_step_it_answers(sk128, memory, client) -> None:  # noqa: F811
    """PUT is step 0 of an upload, each ROWS the next (DESIGN.md section 6: a step counter in every message)."""
    put = _put(sk128, "steps")
    ack = _ask(client, put)
    assert (ack.kind, ack.step) == (Kind.ACK, 0)
    ack = _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4)))
    assert (ack.kind, ack.step) == (Kind.ACK, 1)
    assert _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4})).kind == Kind.STORED


def test_a_scaling_by_a_factor_below_one_is_a_scaling(sk128, memory, client, stored) -> None:  # noqa: F811
    """Enc(α) with α = 0.5 and a declared bound of 0.5 (below 1: positive is the rule) scales on the memory."""
    shutil.copy(stored, memory.root / "half.h5")
    with open_archive(stored, content=False) as archive:
        alpha = encrypt_alpha(archive.public_key, stored_signals(archive), (0.5, 0.5), alpha_bound=0.5)
    reply = _ask(client, scale_message("half", alpha, "halved", False, False))
    assert reply.kind == Kind.SCALED, reply.meta
    with open_archive(memory.root / "halved.h5") as archive:
        assert decrypt_scalings(archive, sk128) == {name: 0.5 for name in archive.signals}
