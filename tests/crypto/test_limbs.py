"""The limb buffers and their Montgomery products: C against Python against plain integers, for every width."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig

import gmpy2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encmc_cli.crypto.fast import limbs
from encmc_cli.crypto.fast.limbs import Field

needs_c = pytest.mark.skipif(limbs.native is None, reason="the C part was not built here")

#: Limb counts with a specialized C product (2, 4, 8, 16, 32, 48, 64) and the generic one in between.
#: 320-448: 5-7 limbs (generic scalar code, IFMA); 832: 13 limbs, where 52 L = 64 n (no extra division).
BITS = [3, 61, 64, 65, 127, 128, 129, 200, 320, 384, 448, 511, 832, 1000, 1024, 2047, 2048, 2049, 3072, 4096]


def _odd_modulus(data, bits: int) -> int:
    return max(3, data.draw(st.integers(2 ** (bits - 1), 2**bits - 1)) | 1)


def _scalar_codes() -> list[bool]:
    """The codes of the scalar products this machine runs, as the ``portable`` flag of limbs.scalar_code: the
    mulx/adcx/adox code where the CPU has it, and the portable C code everywhere."""
    if limbs.native is None:
        return [True]
    current = limbs.scalar_code()
    try:
        return [False, True] if limbs.scalar_code(False) == "adx" else [True]
    finally:
        limbs.scalar_code(current == "portable")


@pytest.fixture
def restore_scalar_code():
    """Puts the scalar products back on the code they ran before the test."""
    before = limbs.scalar_code()
    yield
    limbs.scalar_code(before == "portable")


def _fields(p: int) -> list[Field]:
    """Every way this machine computes mod p: each C kernel, and Python with each kernel's R."""
    kernels = limbs.native.kernels() if limbs.native is not None else (0,)
    return [Field(p, kernel=k) for k in kernels] + [Field(p, use_native=False, kernel=k) for k in (0, 1)]


@settings(max_examples=200)
@given(data=st.data(), bits=st.sampled_from(BITS))
def test_products_are_montgomery_products_for_every_width_and_kernel(data, bits: int, restore_scalar_code) -> None:
    """mont(a, b) = a b R^-1 mod p, canonical, for a anywhere the limbs reach and b below p, with gathers; from
    each C kernel (scalar, in its portable C and its mulx/adcx/adox code where the CPU has it, and AVX-512 IFMA
    where the CPU has it: eight lanes, so lengths 1..19 cover full and partial batches) and from Python."""
    p = _odd_modulus(data, bits)
    fields = _fields(p)
    limit = fields[0].limit
    a = data.draw(st.lists(st.one_of(st.integers(0, limit - 1), st.sampled_from([0, 1, p - 1, p, limit - 1])),
                           min_size=1, max_size=19))
    b = data.draw(st.lists(st.one_of(st.integers(0, p - 1), st.sampled_from([0, 1, p - 1])), min_size=1, max_size=19))
    ia = np.array(data.draw(st.lists(st.integers(0, len(a) - 1), min_size=len(b), max_size=len(b))), dtype=np.int64)
    for portable in _scalar_codes():
        limbs.scalar_code(portable)
        for field in fields:
            expected = [a[i] * y * pow(field.R, -1, p) % p for i, y in zip(ia.tolist(), b)]
            got = field.to_ints(field.mul(field.from_ints(a), field.from_ints(b), ia, None))
            assert got == expected, (field.kernel, field.use_native, limbs.scalar_code())


@settings(max_examples=50)
@given(data=st.data(), bits=st.sampled_from(BITS), which=st.integers(0, 3))
def test_conversions_and_inverses(data, bits: int, which: int) -> None:
    """Montgomery form there and back, batch inverses, and the archive's big-endian rows, both ways."""
    p = _odd_modulus(data, bits)
    choices = _fields(p)
    field = choices[which % len(choices)]
    values = data.draw(st.lists(st.integers(1, p - 1), max_size=10))
    if p > 3:  # only primes invert everything: use a prime modulus for the inverses
        p = int(gmpy2.next_prime(p))
        if p.bit_length() != field.p_int.bit_length() or (p.bit_length() + 63) // 64 != field.n:
            return
        field = Field(p, use_native=field.use_native, kernel=field.kernel)
        values = [v % p or 1 for v in values]
    x = field.from_ints(values)
    assert field.to_ints(field.from_mont(field.to_mont(x))) == values
    inv = field.to_ints(field.from_mont(field.batch_invert_mont(field.to_mont(x))))
    assert inv == [pow(v, -1, p) for v in values]
    w = (p.bit_length() + 7) // 8
    rows = field.rows(x, w)
    assert rows.shape == (len(values), w) and rows.dtype == np.uint8
    assert [int.from_bytes(r.tobytes(), "big") for r in rows] == values
    assert np.array_equal(field.from_rows(rows), x)


@needs_c
def test_the_assembly_runs_wherever_the_cpu_has_bmi2_and_adx(restore_scalar_code) -> None:
    """The mulx/adcx/adox code is chosen exactly where the kernel reports BMI2 and ADX (so that the tests of both
    scalar codes test both wherever they can), and ENCMC_PRODUCTS=portable turns it off."""
    import platform
    from pathlib import Path

    cpuinfo = Path("/proc/cpuinfo")
    if platform.machine() not in ("x86_64", "AMD64") or not cpuinfo.exists():
        pytest.skip("the assembly is x86-64's; the flags are read from Linux's /proc/cpuinfo")
    flags = next((line.split(":", 1)[1].split() for line in cpuinfo.read_text().splitlines()
                  if line.startswith("flags")), [])
    assert (limbs.scalar_code(False) == "adx") == ("bmi2" in flags and "adx" in flags)
    assert limbs.scalar_code(True) == "portable"
    code = "import encmc_cli.crypto.fast.limbs as l; print(l.scalar_code(), l.arithmetic())"
    env = {**os.environ, limbs.KERNEL_VARIABLE: "portable"}
    shown = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert shown.startswith("portable ") and "mulx" not in shown


@needs_c
@pytest.mark.parametrize("limbs_count", [2, 4, 8, 16, 32, 48, 64])
def test_the_carries_at_their_largest(limbs_count: int, restore_scalar_code) -> None:
    """The operands where every carry of a row is set: p = 2^(64 n) - 1 (every limb all ones, ninv = 1), a = p
    and 2^(64 n) - 1, b = p - 1, and a p whose top limb alone is all ones; each scalar code gives the plain
    integers' answer (the ADX code's two carry chains overflow into t_n and t_(n+1) exactly here)."""
    limit = 1 << (64 * limbs_count)
    for p in (limit - 1, limit - (1 << (64 * limbs_count - 64)) + 1 | 1, (limit >> 1) + 1):
        for portable in _scalar_codes():
            limbs.scalar_code(portable)
            field = Field(p, kernel=0)
            a, b = [limit - 1, p, p - 1, 1, 0], [p - 1, p - 1, p - 1, p - 1, p - 1]
            expected = [x * y * pow(field.R, -1, p) % p for x, y in zip(a, b)]
            assert field.to_ints(field.mul(field.from_ints(a), field.from_ints(b))) == expected, limbs.scalar_code()


#: BITS and moduli whose top limb holds one bit, at the widths with assembly (16, 32, 48 and 64 limbs)
TABLE_BITS = BITS + [961, 1985, 3009, 4033]


@settings(max_examples=150)
@given(data=st.data(), bits=st.sampled_from(TABLE_BITS))
def test_products_by_constants_from_their_tables_are_montgomery_products(data, bits: int, restore_scalar_code,
                                                                          monkeypatch) -> None:
    """A constant's table (Field.constants) gives the very residue mont(a, b) of the constant itself, for a
    anywhere the limbs reach, with gathers, for every width (the specialized ones and the generic code, forced on
    where the default keeps the plain products), from each scalar code, each kernel, and from the Python
    computation of the same sum of digits times table rows (the C part switched off after the tables were made)."""
    p = _odd_modulus(data, bits)
    kernels = limbs.native.kernels() if limbs.native is not None else (0,)
    limit = 1 << (64 * ((p.bit_length() + 63) // 64))
    a = data.draw(st.lists(st.one_of(st.integers(0, limit - 1), st.sampled_from([0, 1, p - 1, p, limit - 1])),
                           min_size=1, max_size=12))
    b = data.draw(st.lists(st.one_of(st.integers(0, p - 1), st.sampled_from([0, 1, p - 1])), min_size=1, max_size=12))
    ia = np.array(data.draw(st.lists(st.integers(0, len(a) - 1), min_size=len(b), max_size=len(b))), dtype=np.int64)
    for kernel in kernels:
        for portable in _scalar_codes():
            limbs.scalar_code(portable)
            field = Field(p, kernel=kernel, tables=True)
            assert field.table_rows == (-(-field.n // limbs.native.FIXED_DIGIT) if limbs.native is not None else 0)
            A, B = field.from_ints(a), field.from_ints(b)
            expected = [a[i] * y * pow(field.R, -1, p) % p for i, y in zip(ia.tolist(), b)]
            tables = field.constants(B)
            got = field.mul_constants(A, tables, ia, None)
            assert field.to_ints(got) == expected, (kernel, limbs.scalar_code())
            assert np.array_equal(got, field.mul(A, B, ia, None))
            if field.table_rows:
                with monkeypatch.context() as m:  # the tables made before, and tables made now
                    m.setattr(limbs, "native", None)
                    assert field.to_ints(field.mul_constants(A, tables, ia, None)) == expected
                    assert np.array_equal(field.constants(B), tables)


@needs_c
@pytest.mark.parametrize("limbs_count", [2, 5, 16, 32, 48, 64])
def test_products_from_tables_with_the_carries_at_their_largest(limbs_count: int, restore_scalar_code) -> None:
    """The table product where every carry is set: p = 2^(64 n) - 1, a p with only its top limb all ones, the
    smallest p of 64 n bits and the smallest of n limbs, a = 2^(64 n) - 1 (every digit all ones), b = p - 1; the
    sum of a table's rows reaches its bound of n + D + 1 limbs here and every reduction row carries out."""
    limit = 1 << (64 * limbs_count)
    for p in (limit - 1, limit - (1 << (64 * limbs_count - 64)) + 1 | 1, (limit >> 1) + 1,
              (1 << (64 * limbs_count - 64)) + 1):
        for portable in _scalar_codes():
            limbs.scalar_code(portable)
            field = Field(p, kernel=0, tables=True)
            a, b = [limit - 1, p, p - 1, 1, 0, limit - 1], [p - 1, p - 1, p - 1, p - 1, p - 1, 1]
            expected = [x * y * pow(field.R, -1, p) % p for x, y in zip(a, b)]
            got = field.mul_constants(field.from_ints(a), field.constants(field.from_ints(b)))
            assert field.to_ints(got) == expected, limbs.scalar_code()


@needs_c
def test_tables_and_their_modulus_must_agree() -> None:
    """A modulus tuple whose table rows are not p's, or a buffer that is not whole tables: refused, never a read
    past a buffer; plain constants and tables are told apart only by the modulus given with them."""
    field = Field(int(gmpy2.next_prime(2**2047)), tables=True)
    a = field.from_ints([1, 2, 3])
    tables = field.constants(a)
    out = np.empty((3, field.n), dtype=np.uint64)
    native = limbs.native
    native.mul(out, a, tables, field.p, field.cmod, None, None)
    assert field.to_ints(out) == field.to_ints(field.mul(a, a))
    with pytest.raises(ValueError, match="rows"):
        native.mul(out, a, tables, field.p, (field.ninv, field.kernel, field.table_rows + 1), None, None)
    with pytest.raises(ValueError, match="tables"):
        native.mul(out, a, tables.ravel()[: -field.n], field.p, field.cmod, None, None)
    with pytest.raises(ValueError):  # three tables read as residues: 24 constants for 3 products
        native.mul(out, a, tables, field.p, field.mod, None, None)
    with pytest.raises(TypeError):
        native.mul(out, a, tables, field.p, [field.ninv, field.kernel], None, None)
    with pytest.raises(IndexError):
        native.mul(out, a, tables, field.p, field.cmod, None, np.array([0, 1, 3], dtype=np.int64))
    with pytest.raises(ValueError):
        native.scale_rows(b"\x01" * field.width, tables[0].tobytes()[:-8], field.p, field.cmod, field.width)
    with pytest.raises(ValueError):  # residues in the shape of one table: refused before the C part reads them
        field.mul_constants(a[:1], tables.reshape(-1, field.n)[:8].reshape(1, 8, field.n)[:, :4])


@needs_c
def test_constants_beyond_the_table_budget_stay_residues(monkeypatch, sk2048) -> None:
    """More constants than MAX_TABLE_BYTES holds as tables (a service's Enc(Φ) of thousands of entries at a large
    key) stay plain residues, with the modulus that says so; the products are the same, and so is the whole
    loop, whose Enc(Φ) and Dec+ constants then take the plain products."""
    field = Field(int(gmpy2.next_prime(2**2047)), tables=True)
    b = field.from_ints(list(range(5, 45)))
    a = field.from_ints([3**k for k in range(40)])
    assert field.constants(b).ndim == 3 and field.modulus_for(field.constants(b)) == field.cmod
    monkeypatch.setattr(limbs, "MAX_TABLE_BYTES", 39 * field.table_rows * field.width)
    plain = field.constants(b)
    assert plain.shape == b.shape and field.modulus_for(plain) == field.mod
    assert np.array_equal(field.mul_constants(a, plain), field.mul(a, b))
    assert field.constants(b[:39]).ndim == 3  # exactly the budget: tables
    monkeypatch.setattr(limbs, "MAX_TABLE_BYTES", 0)
    _assert_fast_loop_is_reference(sk2048, steps=6, worker=False)


def test_first_outside_finds_zero_p_and_above() -> None:
    field = Field(2**127 - 1)
    for native in (True, False):
        f = field if native else Field(field.p_int, use_native=False)
        p = f.p_int
        assert f.first_outside(f.from_ints([1, 5, p - 1])) == -1
        for bad in (0, p, p + 1, f.limit - 1):
            assert f.first_outside(f.from_ints([1, 2, bad, 0])) == 2


@needs_c
def test_c_refuses_what_does_not_fit() -> None:
    """Sizes that disagree, indices out of range, an even modulus or a wrong -1/p: a ValueError or IndexError,
    never a read past a buffer."""
    field = Field(2**127 - 1)
    a = field.from_ints([1, 2, 3])
    out = np.empty((3, field.n), dtype=np.uint64)
    native = limbs.native
    with pytest.raises(IndexError):
        native.mul(out, a, a, field.p, field.mod, np.array([0, 1, 3], dtype=np.int64), None)
    with pytest.raises(IndexError):
        native.mul(out, a, a, field.p, field.mod, None, np.array([0, -1, 2], dtype=np.int64))
    with pytest.raises(ValueError):
        native.mul(out[:2], a, a, field.p, field.mod, None, None)
    with pytest.raises(ValueError):
        native.mul(out, a, a, field.p, (field.ninv + 2, field.kernel), None, None)
    with pytest.raises(ValueError):
        native.mul(out, a, a, field.p, (field.ninv, 7), None, None)  # no such kernel
    with pytest.raises(ValueError):
        native.mul(out, a, a, np.array([4, 0], dtype=np.uint64), field.mod, None, None)
    with pytest.raises(ValueError):
        native.mul(out, a.ravel()[:5], a, field.p, field.mod, None, None)
    with pytest.raises(ValueError):
        Field(4)


@needs_c
def test_c_refuses_malformed_sizes_found_in_review() -> None:
    """A table size that wraps around (rows = 2^60 + 1 once read past a one-row table), Dec+'s index arrays of
    the wrong length or visiting an entry twice, rows too narrow for p: one clear error each."""
    field = Field(2**61 - 1)
    native = limbs.native
    table = np.zeros((1, 2, field.n), dtype=np.uint64)
    out = np.empty((1, field.n), dtype=np.uint64)
    with pytest.raises(ValueError):
        native.powers(out, table, field.p, field.mod, 2**60 + 1, 1, bytes([2]), 1)
    entries, n = 2, field.n
    products = np.ones((entries, 2, n), dtype=np.uint64)
    const = np.ones((entries, n), dtype=np.uint64)
    column = np.ones((1, n), dtype=np.uint64)
    ends = np.array([entries], dtype=np.int64)
    sums = np.empty((1, n + 1), dtype=np.uint64)

    def dec(cols, order):
        return native.dec_sums(products, const, const, np.array(cols, dtype=np.int64), column, column,
                               np.array(order, dtype=np.int64), ends, field.p, field.q, field.mod, sums,
                               sums.copy(), np.empty(entries, dtype=np.uint8))

    assert dec([0, 0], [1, 0]) >= 0
    for cols, order in (([0], [0, 1]), ([0, 0], [0]), ([0, 0], [0, 0])):
        with pytest.raises(ValueError):
            dec(cols, order)
    factor = field.to_mont(field.from_ints([3]))
    with pytest.raises(ValueError):
        native.scale_rows(b"\x01" * 14, factor, field.p, field.mod, 7)  # 7 bytes cannot hold a 61-bit p
    with pytest.raises(ValueError):
        field.rows(field.from_ints([5]), 9)
    with pytest.raises(ValueError):
        field.rows(field.from_ints([5]), 7)


def test_the_c_part_is_built_wherever_a_compiler_is() -> None:
    """A machine with a C compiler gets the C arithmetic: it needs nothing else (no GMP header), and a silent
    fallback would hide a broken build behind slower but passing tests."""
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if not shutil.which(cc):
        pytest.skip("no C compiler here: the Python arithmetic is expected")
    assert limbs.native is not None, f"{cc} is here, but encmc_cli/crypto/fast/_montgomery.c was not built"
    assert limbs.arithmetic().startswith("C ")


def _assert_fast_loop_is_reference(sk, steps: int, worker: bool) -> None:
    """``steps`` of the contact session on the fast path give the reference path's signals bit for bit."""
    from encmc_cli.loops.saving import run_saving
    from encmc_cli.roles.plant import LoopOptions
    from encmc_cli.sim.scenarios import get_scenario

    scenario = get_scenario("contact")
    scenario = scenario.override({"duration": steps * scenario.Ts})
    fast = run_saving(scenario, sk, options=LoopOptions(worker=worker))[0]
    reference = run_saving(scenario, sk, options=LoopOptions(fast=False))[0]
    for name in ("theta_l", "theta_f", "tau_hat_l", "tau_hat_f", "current_l", "current_f"):
        assert np.array_equal(fast[name], reference[name]), name


@needs_c
@pytest.mark.parametrize("kernel", ["adx", "portable", 1])
@pytest.mark.parametrize("bits", [128, 2048])
def test_the_loop_is_the_reference_loop_with_every_kernel(monkeypatch, restore_scalar_code, kernel, bits: int) -> None:
    """The whole encrypted loop (⊗, Dec+, encryption, randomness, with its worker) on each product kernel gives
    the reference path's currents bit for bit; ENCMC_PRODUCTS=scalar picks the scalar kernel, on the code of
    limbs.scalar_code ("adx" where the CPU has mulx and adcx / adox, else "portable")."""
    from encmc_cli.crypto import secret

    if kernel == 1 and kernel not in limbs.native.kernels():
        pytest.skip("this CPU has no AVX-512 IFMA")
    if kernel == "adx" and limbs.scalar_code(False) != "adx":
        pytest.skip("this CPU has no BMI2 and ADX")
    if kernel == "adx" and bits == 128:
        pytest.skip("a 128-bit modulus (2 limbs) takes the C code on every CPU (the portable case covers it)")
    if kernel in ("adx", "portable"):
        monkeypatch.setenv(limbs.KERNEL_VARIABLE, "scalar")
        assert limbs.scalar_code(kernel == "portable") == kernel
        kernel = 0
    else:
        monkeypatch.delenv(limbs.KERNEL_VARIABLE, raising=False)
    sk = secret.generate(bits)
    if kernel == 1 and sk.public.group.field.n <= limbs.IFMA_ABOVE_LIMBS:  # small moduli stay scalar
        assert sk.public.group.field.kernel == 0
        sk.public.group.__dict__["field"] = Field(sk.public.group.p, sk.public.group.q, kernel=1)
    assert sk.public.group.field.kernel == kernel
    _assert_fast_loop_is_reference(sk, steps=12, worker=True)


def test_the_loop_without_the_c_part_is_the_reference_loop(monkeypatch) -> None:
    """A machine without a C compiler runs every fast path in Python (tables, pool, ⊗, Dec+): the same currents,
    bit for bit, as the reference path."""
    from encmc_cli.crypto import secret

    monkeypatch.setattr(limbs, "native", None)
    sk = secret.generate(128)
    assert sk.public.group.field.native is None and limbs.arithmetic().startswith("Python")
    _assert_fast_loop_is_reference(sk, steps=8, worker=False)
