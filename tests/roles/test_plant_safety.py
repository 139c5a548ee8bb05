"""The plant side is the actuator's last line of defence: attacks on what it receives must stop it safely.

Each attack is one an adversary with the archive and its public key (or on the controller side) can mount; each
failed on encmc 0.1 (a command above the bound, a sign that followed s's parity, a ZeroDivisionError, an
OverflowError) and must now end in a SafeStop before anything is applied.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import gmpy2
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc, whole_products

import encmc_cli as encmc
from encmc_cli.crypto import elgamal, secret
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.errors import CiphertextError, PlaintextOverflowError, SafeStop
from encmc_cli.loops.loading import loading_steps
from encmc_cli.memory import reader, writer
from encmc_cli.memory.format import HistoryEntry, to_rows, width
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import LoopOptions, PlantSide
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario

# bounds of the crypto checks' tests: wide, so that the random signals below decode within them (the robot's
# own limits, 0.2 A and 10 rad/s, are the subject of tests/roles/test_limits.py)
BOUNDS = get_scenario("free").override({"bounds.current": 20.0, "bounds.omega": 50.0}).bounds.own(
    design.ControllerParameters())
TAMPERED_STEP = 30


def _with_row_replaced(source: Path, target: Path, step: int, theta: float) -> None:
    """An attacker's archive: row ``step`` of θ replaced by a fresh Enc(theta) under the archive's public key,
    the digest recomputed (the memory's integrity is not what this test is about)."""
    with reader.open_archive(source) as archive:
        pk, spec = archive.public_key, archive.signals["theta"]
        blocks = []
        for start, block in archive.stream(raw=True):
            rows = {name: np.array(r) for name, r in block.items()}
            if start <= step < start + len(rows["theta"]):
                forged = elgamal.encrypt(pk, np.array([theta]), spec.gain, bound=abs(theta))
                rows["theta"][step - start] = to_rows(forged.c1, forged.c2, width(pk))[0]
            blocks.append(rows)
        history = [HistoryEntry(attrs) for attrs in archive.history]
        writer.write_archive(target, pk, dict(archive.session), list(archive.signals.values()), history, blocks)


@pytest.fixture
def forged(tmp_path: Path, sk128) -> Path:
    encmc.record(sk128, encmc.build_scenario("free", duration=1.0, seed=1), out=tmp_path / "good.h5")
    _with_row_replaced(tmp_path / "good.h5", tmp_path / "forged.h5", TAMPERED_STEP, 300.0)
    return tmp_path / "forged.h5"


def test_a_forged_row_stops_the_follower_before_any_command_above_the_bound(forged: Path, sk128) -> None:
    """Enc(300 rad) in the archive: encmc 0.1 commanded 92 A against a 20 A bound for a period."""
    scenario = get_scenario("free").override({"duration": 1.0})
    currents = []
    with reader.open_archive(forged, content=False) as archive:
        with pytest.raises(SafeStop) as info:
            for k, _, follower, (psi,) in loading_steps(scenario, sk128, archive, LoopOptions()):
                currents.append(psi[design.CURRENT_OUT])
    assert info.value.step == TAMPERED_STEP and len(currents) == TAMPERED_STEP
    assert max(abs(i) for i in currents) <= scenario.arm.current_limit
    assert "exceeds its declared bound" in str(info.value)


def test_replay_cli_reports_the_safe_stop_in_one_line_and_in_json(forged: Path, tmp_path: Path, sk128) -> None:
    keyfile = tmp_path / "k"
    encmc.save_key(sk128, keyfile)
    proc = run_encmc("replay", str(forged), "--key", str(tmp_path / "k.key"))
    assert_one_line_error(proc, f"safe stop at step {TAMPERED_STEP}", "zero current")
    proc = run_encmc("replay", str(forged), "--key", str(tmp_path / "k.key"), "--json")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    stop = json.loads(proc.stdout)["safe_stop"]
    assert stop["step"] == TAMPERED_STEP and stop["current_commanded"] == 0.0 and stop["value"] > stop["bound"]


def _plant_and_products(sk, seed: int = 0, shared: bool = True):
    """A plant side, one step's genuine products as the controller side sends them (their second components),
    the other arm's Enc(θ, τ̂e) and the whole products (both components: what the plant side completes them to).
    ``shared``: both arms' plant sides share their hints (the default loop), and the plant side has decrypted
    these products once, so that it keeps their plan and the attacks below meet its one-call usual step first
    (``HintDecPlus.usual_psi``); otherwise the other arm's columns have no hints and are decrypted in full."""
    plant = PlantSide(sk, 1e6, BOUNDS, LoopOptions(worker=False))
    ctrl = ControllerSide(*plant.parameters(design.controller_matrix(), 1e6))
    rng = np.random.default_rng(seed)
    other = PlantSide(sk, 1e6, BOUNDS, hints=plant.hints if shared else None).send(rng.uniform(-0.1, 0.1, 9))[[5, 7]]
    own = plant.send(rng.uniform(-0.1, 0.1, 9))
    products = ctrl.products(own, other)
    if shared:
        reference = plant._dec_plus_checked(products, other)
        assert np.array_equal(plant.dec_plus.usual_psi(products, sk.public.group.log2_q, plant.psi_bounds,
                                                       plant._sent_columns(other)), reference)
    return plant, products, other, whole_products(ctrl, own, other)


def _altered(whole: CipherArray, entry: int, c1=None, c2=None) -> CipherArray:
    """The whole products with one entry's components replaced (what Dec+ behind the checks is given)."""
    a1, a2 = list(whole.c1), list(whole.c2)
    if c1 is not None:
        a1[entry] = c1
    if c2 is not None:
        a2[entry] = c2
    return CipherArray(whole.group, a1, a2, whole.shape, whole.gain, whole.magnitude_bits)


def _sent(whole: CipherArray) -> SecondComponents:
    """What a controller side would send for ``whole``: its second components."""
    return SecondComponents.of(whole)


def _key_with_parity(parity: int) -> secret.SecretKey:
    while True:
        key = secret.generate(128)
        if key.s % 2 == parity:
            return key


@pytest.mark.parametrize("parity", [0, 1], ids=["even-s", "odd-s"])
@pytest.mark.parametrize("entry", [0, 40, 87])
@pytest.mark.parametrize("fast", ["fast", "separate", "reference"])
def test_no_c1_of_the_controller_sides_choosing_is_ever_decrypted(parity: int, entry: int, fast: str) -> None:
    """p - c1 is outside G (−1 is a non-residue mod a safe prime): decrypting it would give ±m by s's parity, one
    bit of s per try. The controller side sends no c1 (protocol version 3): a reply of whole ciphertexts (p - c1 in
    one entry, or in a whole column) is refused as not being second components, and p - c2 (which would flip the
    sign of the plaintext) as a deviation, for both parities and on every path (hints shared by both arms' plant
    sides, a plant side of its own, the reference), before anything is decrypted: no exponentiation with s ever
    meets a c1 the controller side chose."""
    sk = _key_with_parity(parity)
    plant, products, other, whole = _plant_and_products(sk, shared=fast != "separate")
    if fast == "reference":
        plant.dec_plus = None
    powers = []
    plant._inverse_power = lambda c1: powers.append(c1)  # a full decryption would call it (or Dec of the key)
    p = whole.group.p
    column = [e for e in range(88) if e % 11 == 5]  # every entry of one column (the other arm's θ)
    for chosen in (_altered(whole, entry, c1=p - whole.c1[entry]),
                   CipherArray(whole.group, [p - c if e in column else c for e, c in enumerate(whole.c1)],
                               whole.c2, whole.shape, whole.gain, whole.magnitude_bits)):
        with pytest.raises(SafeStop, match="not the second components") as info:
            plant.receive(chosen, other)
        assert info.value.report()["cause"] == "controller"
    with pytest.raises(SafeStop, match="not Enc\\(Φ\\) ⊗ Enc\\(ξ\\) of this step") as info:
        plant.receive(_sent(_altered(whole, entry, c2=p - whole.c2[entry])), other)
    assert info.value.report()["cause"] == "controller"
    assert powers == []
    assert plant.receive(products, other) is not None  # the honest reply still passes


@pytest.mark.parametrize("c2", [0, "p", "p+1", "R-1"])
def test_components_outside_1_to_p_minus_1_are_refused(sk, c2) -> None:
    """c1 = 0 raised ZeroDivisionError in encmc 0.1 (the controller side sends no c1 now); every out-of-range c2
    is a SafeStop (R - 1: every limb all ones, the largest value a buffer can hold)."""
    plant, products, other, whole = _plant_and_products(sk)
    p = whole.group.p
    value = {"p": p, "p+1": p + 1, "R-1": whole.group.field.limit - 1}.get(c2, c2)
    data = products.data.copy()
    data[3] = whole.group.field.from_ints([value])[0]
    with pytest.raises(SafeStop, match="outside 1..p-1"):
        plant.receive(SecondComponents(products.group, data, products.shape, products.gain,
                                       products.magnitude_bits), other)


def test_a_negative_or_too_wide_component_cannot_become_a_ciphertext_array(sk) -> None:
    """A component is a fixed-width unsigned buffer: -1 or a value wider than p's words is refused when the
    array is made, with one clear error, before any role could use it."""
    *_, whole = _plant_and_products(sk)
    for bad in (-1, whole.group.field.limit):
        with pytest.raises(CiphertextError, match="negative or wider"):
            _altered(whole, 3, c1=bad, c2=None)


def test_a_huge_plaintext_is_refused_not_an_overflow(sk) -> None:
    """A product replaced by a valid ciphertext of a huge plaintext (m = g^(10^9 + 7), of the order of p): encmc 0.1
    gave 'internal error: OverflowError'; now it is refused as a deviation before it is decoded, and the decoder
    behind that check refuses it too (its row sum is beyond the products' headroom)."""
    plant, products, other, whole = _plant_and_products(sk)
    big = sk.public.encrypt_elements([gmpy2.powmod(sk.public.group.g, 10**9 + 7, sk.public.group.p)])
    altered = _altered(whole, 12, c1=big[0][0], c2=big[1][0])
    with pytest.raises(SafeStop, match="not Enc"):
        plant.receive(_sent(altered), other)
    with pytest.raises(PlaintextOverflowError, match="beyond the headroom"):
        plant.dec_plus(altered, (1 << 55) * 11)


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "reference"])
def test_a_row_sum_of_63_bits_beyond_the_headroom_is_refused(sk, fast: bool) -> None:
    """The decoder behind the exact check (a second line: honest products stay within their headroom). Below 2^63
    the fast Dec+ makes ψ in C: its headroom check must refuse what the reference refuses, for a product replaced
    by a valid ciphertext of 2^60 and for a limit below the plaintexts (what lying bounds would give). Through
    receive, both are deviations."""
    plant, products, other, whole = _plant_and_products(sk)
    assert math.ceil(max(whole.magnitude_bits.ravel())) <= 55  # 2^60 is beyond 2^55 x 11, within 63 bits
    m = sk.public.encrypt_elements([gmpy2.mpz(2) ** 60])
    altered = _altered(whole, 12, c1=m[0][0], c2=m[1][0])
    low = CipherArray(whole.group, whole.c1, whole.c2, whole.shape, whole.gain, np.full(whole.shape, 1.0))
    for forged in (altered, low):
        with pytest.raises(SafeStop, match="not Enc"):
            plant.receive(_sent(forged), other)

    def decode(forged: CipherArray, limit: int):
        if fast:
            return plant.dec_plus(forged, limit)
        elements = sk.decrypt_elements(forged.c1, forged.c2)
        return plant._row_sums(elements, forged.gain, sk.public.group, limit)

    for forged, limit in ((altered, (1 << 55) * 11), (low, (1 << 1) * 11)):
        with pytest.raises(PlaintextOverflowError, match="beyond the headroom"):
            decode(forged, limit)


def test_a_decoded_current_above_the_bound_is_never_returned() -> None:
    """Whatever the products decode to, ψ is checked row by row before it is returned: 92 A against 20 A (what
    encmc 0.1 commanded for one period) stops the plant side, naming the current and its bound."""
    plant = PlantSide(None, 1e6, BOUNDS)
    plant.parameters(design.controller_matrix(), 1e6)
    products = np.zeros(88)
    assert np.array_equal(plant.receive(products, None), np.zeros(8))
    products[design.CURRENT_OUT * 11] = 92.0
    with pytest.raises(SafeStop, match="signal 'current' = 92 exceeds its declared bound 20") as info:
        plant.receive(products, None)
    assert info.value.report()["signal"] == "current" and info.value.report()["bound"] == 20.0
    assert info.value.report()["cause"] == "signal"


@pytest.mark.parametrize("field, value", [("magnitude_bits", float("nan")), ("magnitude_bits", 1e4),
                                          ("magnitude_bits", -1.0), ("gain", 0.0), ("gain", float("inf"))])
def test_metadata_the_controller_side_attaches_is_not_trusted(sk, field: str, value: float) -> None:
    """The gains and magnitude bounds riding on the products are checked, never a crash (NaN made
    ``math.ceil`` raise; a gain of 0 divided by zero)."""
    plant, products, other, _ = _plant_and_products(sk)
    attrs = {"gain": products.gain, "magnitude_bits": products.magnitude_bits}
    attrs[field] = np.full(products.shape, value)
    forged = SecondComponents(products.group, products.data, products.shape, attrs["gain"], attrs["magnitude_bits"])
    with pytest.raises(SafeStop, match="gains or magnitude bounds are invalid"):
        plant.receive(forged, other)


@pytest.mark.parametrize("gain, bits", [("empty", None), (None, "empty"), ("short", None), ("scalar", None)])
def test_metadata_of_the_wrong_shape_is_refused_not_a_crash(sk, gain, bits) -> None:
    """Products made without the public constructor's broadcasting (a remote payload, a bug): gains or bounds
    that do not have one entry per product are a SafeStop, not a ValueError out of a reduction."""
    plant, products, other, _ = _plant_and_products(sk)
    forms = {"empty": np.zeros(0), "short": np.ones(3), "scalar": 1e12, None: None}
    forged = SecondComponents(products.group, products.data, products.shape,
                              products.gain if gain is None else forms[gain],
                              products.magnitude_bits if bits is None else forms[bits])
    with pytest.raises(SafeStop, match="gains or magnitude bounds are invalid"):
        plant.receive(forged, other)


def test_products_claiming_another_group_are_refused(sk128, sk2048) -> None:
    """The plant side decrypts in its own group, never in the one the products claim."""
    plant, products, other, _ = _plant_and_products(sk128)
    plant.dec_plus = None  # the reference path, where a forged group once chose the membership check
    foreign = SecondComponents(sk2048.public.group, products.data, products.shape, products.gain,
                               products.magnitude_bits)
    with pytest.raises(SafeStop, match="not ciphertexts of this plant side's key"):
        plant.receive(foreign, other)


def test_export_of_a_huge_plaintext_is_one_line(tmp_path: Path, sk2048) -> None:
    """A valid ciphertext of m ~ p in an archive made export raise OverflowError (float(m)); now it is refused."""
    encmc.save_key(sk2048, tmp_path / "k")
    encmc.record(sk2048, encmc.build_scenario("free", duration=0.2, seed=1), out=tmp_path / "good.h5")
    with reader.open_archive(tmp_path / "good.h5") as archive:
        pk = archive.public_key
        blocks = [{n: np.array(r) for n, r in b.items()} for _, b in archive.stream(raw=True)]
        big = pk.encrypt_elements([gmpy2.powmod(pk.group.g, 10**9 + 7, pk.group.p)])
        blocks[0]["theta"][3] = to_rows(big[0], big[1], width(pk))[0]
        writer.write_archive(tmp_path / "huge.h5", pk, dict(archive.session), list(archive.signals.values()),
                             [HistoryEntry(a) for a in archive.history], blocks)
    proc = run_encmc("export", str(tmp_path / "huge.h5"), "--key", str(tmp_path / "k.key"), "--out",
                     str(tmp_path / "out.csv"))
    assert_one_line_error(proc, "beyond its declared magnitude bound")
    assert not (tmp_path / "out.csv").exists()


def test_a_forged_first_row_is_refused_by_the_start_pose_check(tmp_path: Path, sk128) -> None:
    """Enc(4 rad) at step 0 (beyond θ's bound of π, within the magnitude its gain allows, 2^22 / 1e6 rad): the
    start pose is a decoded value, refused against its bound before the follower is placed or any step runs
    (the stop has no step: it is not the first period's check)."""
    from encmc_cli.roles.plant import start_pose
    encmc.record(sk128, encmc.build_scenario("free", duration=1.0, seed=1), out=tmp_path / "good.h5")
    _with_row_replaced(tmp_path / "good.h5", tmp_path / "first.h5", 0, 4.0)
    scenario = get_scenario("free").override({"duration": 1.0})
    with reader.open_archive(tmp_path / "first.h5") as archive:
        with pytest.raises(SafeStop, match="signal 'theta' = 4 exceeds its declared bound") as info:
            start_pose(archive, sk128, ["theta"], [scenario.arm.encoder_counts], scenario.bounds.theta)
        assert info.value.step is None and info.value.signal == "theta" and info.value.value == pytest.approx(4.0)
        steps = []
        with pytest.raises(SafeStop) as info:
            for k, *_ in loading_steps(scenario, sk128, archive, LoopOptions()):
                steps.append(k)
        assert steps == [] and info.value.step is None and info.value.value == pytest.approx(4.0)
    with reader.open_archive(tmp_path / "good.h5") as archive:  # the honest archive starts where it was recorded
        pose = start_pose(archive, sk128, ["theta"], [scenario.arm.encoder_counts], scenario.bounds.theta)
        assert pose.tolist() == [0.0]


def _square_near(target: int, group, up: bool) -> int:  # noqa: ANN001
    """The element of G nearest ``target`` from above (or from below): a plaintext Dec+ can be given exactly."""
    k = target
    while gmpy2.jacobi(k, group.p) != 1:
        k += 1 if up else -1
    return k


@pytest.mark.parametrize("paired", [False, True], ids=["one-term", "paired"])
def test_the_row_sum_limit_is_the_bound_times_the_columns_incl_a_retimed_replays_two(sk128, paired: bool) -> None:
    """Dec+ refuses a row sum beyond 2^ceil(bits) x its columns: 11, or 13 for a retimed archive's replay
    (θ_other and τ̂e_other come twice). A sum at the limit is decoded (with a gain that keeps ψ small). The
    decoder behind the exact check, given plaintexts no controller side could make honestly."""
    group = sk128.public.group
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    plant.parameters(design.controller_matrix(), 1e6, paired=paired)
    n, limit = plant.rows.size, (1 << 10) * (13 if paired else 11)
    assert n == (88 + 16 if paired else 88)
    row0 = int(np.sum(plant.rows == 0))

    def products(first: int) -> CipherArray:
        k = [first] + [1] * (n - 1)  # row 0 sums to first + row0 - 1
        c1, c2 = sk128.public.encrypt_elements([gmpy2.mpz(v) for v in k])
        return CipherArray(group, c1, c2, (n,), 1e12, 10.0)

    above = _square_near(limit + 1 - (row0 - 1), group, up=True)
    def receive(forged: CipherArray) -> np.ndarray:
        bits = float(forged.magnitude_bits.max())
        return plant._row_sums(sk128.decrypt_elements(forged.c1, forged.c2), forged.gain, group,
                               (1 << math.ceil(bits)) * plant._n_cols)

    with pytest.raises(PlaintextOverflowError, match="beyond the headroom"):
        receive(products(above))
    at = _square_near(limit - (row0 - 1), group, up=False)
    psi = receive(products(at))
    assert psi[0] == pytest.approx((at + row0 - 1) / 1e12) and psi[1] == pytest.approx(np.sum(plant.rows == 1) / 1e12)


def test_sparse_parameters_are_the_non_zero_entries_and_the_full_ones_all_88() -> None:
    phi = design.controller_matrix()
    sparse = PlantSide(None, 1e6, BOUNDS, LoopOptions(sparse=True))
    values, cols = sparse.parameters(phi, 1e6)
    rows, expected_cols = np.nonzero(phi)
    assert np.array_equal(values, phi[rows, expected_cols]) and np.array_equal(cols, expected_cols)
    assert np.array_equal(sparse.rows, rows) and np.all(values != 0) and values.size < 88
    full_values, full_cols = PlantSide(None, 1e6, BOUNDS).parameters(phi, 1e6)
    assert np.array_equal(full_values, phi.ravel()) and np.array_equal(full_cols, np.tile(np.arange(11), 8))


def test_only_a_plant_side_with_a_secret_key_is_encrypted(sk128) -> None:
    plain, keyed = PlantSide(None, 1e6, BOUNDS), PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    assert plain.encrypted is False and keyed.encrypted is True
    assert isinstance(plain.send(np.zeros(9)), np.ndarray) and isinstance(keyed.send(np.zeros(9)), CipherArray)


@pytest.mark.parametrize("counts", [0, 1, 4096, 1000])
def test_the_start_pose_is_rounded_to_the_followers_encoder_counts(tmp_path: Path, sk128, counts: int) -> None:
    """θ = 0.5 rad at step 0 becomes the nearest multiple of 2π / counts (as the encoder reads it); with no
    encoder (0 counts) the decoded value itself."""
    from encmc_cli.roles.plant import start_pose
    encmc.record(sk128, encmc.build_scenario("free", duration=1.0, seed=1), out=tmp_path / "good.h5")
    _with_row_replaced(tmp_path / "good.h5", tmp_path / "half.h5", 0, 0.5)
    with reader.open_archive(tmp_path / "half.h5") as archive:
        (pose,) = start_pose(archive, sk128, ["theta"], [counts], math.pi)
    if counts:
        step = 2 * math.pi / counts
        assert pose == round(0.5 / step) * step
    else:
        assert abs(pose - 0.5) < 1e-4


def test_a_wrong_key_is_named_by_both_fingerprints_first_16_digits(tmp_path: Path, sk128) -> None:
    from encmc_cli.errors import KeyFileError
    from encmc_cli.roles.plant import decrypt_signals
    encmc.record(sk128, encmc.build_scenario("free", duration=0.2, seed=1), out=tmp_path / "a.h5")
    other = secret.generate(128)
    with reader.open_archive(tmp_path / "a.h5") as archive, pytest.raises(KeyFileError) as refused:
        decrypt_signals(archive, other)
    assert str(refused.value).startswith(
        f"the key (fingerprint {other.public.fingerprint[:16]}…) is not the archive's "
        f"({sk128.public.fingerprint[:16]}…)")
