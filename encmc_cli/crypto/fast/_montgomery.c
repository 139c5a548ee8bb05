/* Montgomery arithmetic on fixed-width residues: the hot loops of encmc, with nothing but a C compiler.
 *
 * The parts, one job each, share montgomery.h: kernels.c (the products and their choice per modulus, the ⊗ of
 * arrays), encryption.c (the randomness's fixed-base powers and inverses, eq. (1) with Enc's last product, the hint
 * book), decplus.c (the checks of residues, Dec+ from hints, the plant side's usual step) and scale.c (scale on the
 * archive's rows). This file is the module: its functions' table and its initialization.
 *
 * Every ciphertext array of encmc is one contiguous buffer of 64-bit limbs (see limbs.py): a residue mod p is n
 * limbs, least significant first, in the host's byte order. The functions here work on whole arrays of such
 * residues per call: the controller side's ⊗, the plant side's Dec+ from hints, the last product of encryption,
 * the fixed-base powers of the encryption randomness and `scale`.
 *
 * Why by hand, and why without GMP: gmpy2 has no operation over many residues at once, so in Python every
 * product pays for an object and an interpreter round trip (about 2 us at 2048 bits against about 1.3 us of
 * arithmetic), and GMP's own header is missing on most fresh machines (gmpy2's wheel bundles the library, not
 * its header). A product in Montgomery form needs no division: it is the CIOS method of Koc, Acar and Kaliski
 * ("Analyzing and comparing Montgomery multiplication algorithms", IEEE Micro 1996) on unsigned __int128, which
 * is as fast as GMP's mpn_mul_n followed by an mpn_addmul_1 reduction at 32 limbs when compiled for the CPU
 * (hence the x86-64-v3 clones in kernels.c; portable code is about 1.4x slower: benchmarks/mont_vs_gmp.c). The limb
 * count is a compile-time constant for the common key sizes so the compiler unrolls the inner loops; other
 * sizes take the same code with a run-time count. Where the CPU has BMI2 and ADX (Intel since Broadwell, AMD
 * since Zen), the same CIOS rows run in inline assembly with two carry chains (adx_mul_N in kernels.c), faster than the
 * compiler's single chain. Where the CPU has AVX-512 IFMA, eight independent products run at once in radix 2^52
 * (mont8 in kernels.c). benchmarks/bench.py's "products" block measures each of them.
 *
 * mont(a, b) = a b R^-1 mod p with R = 2^(64 n) (the IFMA kernel: 2^(52 L)), for a < 2^(64 n) and b < p; the
 * result is always < p (canonical), so
 * results compare with memcmp. The final subtraction is branch-free. The table look-ups of the fixed-base powers
 * are not: they index by digits of the secret randomness, which a process sharing this machine's cache could
 * time (the plant side is trusted hardware in this system's model; see limbs.py).
 */
#include "montgomery.h"

static PyMethodDef methods[] = {
    {"kernels", kernels, METH_NOARGS,
     "kernels() -> tuple: the product kernels this machine runs (0: scalar, R = 2^(64 n); 1: AVX-512 IFMA, eight "
     "products at once, R = 2^(52 ceil(64 n / 52)))."},
    {"scalar_products", scalar_products, METH_VARARGS,
     "scalar_products(portable=None) -> 'adx' or 'portable': the code of the scalar products; portable=True makes "
     "it the C code, False the mulx/adcx/adox code where the CPU has BMI2 and ADX."},
    {"mul", mul, METH_VARARGS,
     "mul(out, a, b, p, ninv, ia, ib, a1=None): out[k] = a[ia[k]] b[ib[k]] R^-1 mod p (ia, ib: int64 or None; with "
     "a1, ia indexes a's residues then a1's)."},
    {"scale_rows", scale_rows, METH_VARARGS,
     "scale_rows(raw, factor_mont, p, ninv, width) -> bytes: big-endian residues times factor mod p."},
    {"fixed_base_table", fixed_base_table, METH_VARARGS,
     "fixed_base_table(out, base_mont, one_mont, p, ninv, rows, window): base^(d 2^(window i)) R mod p."},
    {"powers", powers, METH_VARARGS,
     "powers(out, table, p, ninv, rows, window, exponents, ewidth): base^e R mod p per little-endian exponent."},
    {"prefix_products", prefix_products, METH_VARARGS, "prefix_products(out, x, p, ninv): running products."},
    {"back_substitute", back_substitute, METH_VARARGS,
     "back_substitute(out, x, prefix, inverse, p, ninv): every x[k]^-1 from one inverse of the product."},
    {"first_outside", first_outside, METH_VARARGS, "first_outside(x, p): first residue not in 1..p-1, or -1."},
    {"dec_sums", dec_sums, METH_VARARGS, "Dec+ from hints, summed per group of entries (see the source)."},
    {"sums_to_floats", sums_to_floats, METH_VARARGS,
     "sums_to_floats(plus, minus, gains, rows, limit, out) -> 0, 1 (beyond limit) or 2 (wider than 63 bits)."},
    {"dec_plus_psi", dec_plus_psi, METH_VARARGS,
     "dec_plus_psi(products, gains, bits, plan_gains, ...) -> bool: the plant side's usual step of Dec+ (see the "
     "source)."},
    {"put_hints", put_hints, METH_VARARGS,
     "put_hints(table, old_keys, out, triples, n) -> list: a hint book's slot replaced by the hints of out (see the "
     "source)."},
    {"encode_encrypt", encode_encrypt, METH_VARARGS,
     "encode_encrypt(out, values, gains, triples, p, ninv, max_shift, bounds=None) -> bool: eq. (1) and Enc's last "
     "product (False, for the reference sequence, where a value is outside what this path takes or its bound)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_montgomery",
                                    "Montgomery arithmetic on fixed-width limb buffers (see limbs.py).", -1, methods};

PyMODINIT_FUNC
PyInit__montgomery(void)
{
    detect_cpu();
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && PyModule_AddIntConstant(mod, "FIXED_DIGIT", FIXED_DIGIT) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}