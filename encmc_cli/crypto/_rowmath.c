/* The scale arithmetic in C: packed big-endian residues times one factor, mod p (see rowproduct.py).
 *
 * Why by hand: gmpy2 offers no operation over many residues at once, so in Python every product pays for
 * two conversions and an interpreter round trip (about 2.7 us per product at 2048 bits). Here the arithmetic
 * is GMP's on private buffers; it never touches a gmpy2 object, so it does not matter that gmpy2's wheel
 * carries its own copy of GMP.
 *
 * One modulus and one factor serve millions of products, so when the fields are whole 64-bit words the
 * reduction is Montgomery's (REDC, from GMP's public mpn_mul_n / mpn_addmul_1 / mpn_add_n): the factor is
 * stored as f R mod p (R = 2^(64 n)) once, and each product a (f R) R^-1 = a f mod p costs a multiplication
 * and n multiply-accumulate rows instead of mpz_mod's division (1.24 against 1.60 us per 2048-bit product
 * here, multiplication included). Other widths use mpz_mul and mpz_mod. Either way the result is exactly
 * a f mod p, which the tests compare with Python's for every width.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <gmp.h>
#include <string.h>

/* Big-endian fields are read and written in 8-byte words where the width allows: GMP then swaps whole words
 * instead of assembling the number byte by byte (0.19 against 0.34 us per 2048-bit field here). */
static void
load(mpz_t value, const unsigned char *in, Py_ssize_t width)
{
    if (width % 8 == 0)
        mpz_import(value, (size_t)width / 8, 1, 8, 1, 0, in);
    else
        mpz_import(value, (size_t)width, 1, 1, 1, 0, in);
}

static void
store(unsigned char *out, Py_ssize_t width, const mpz_t value)
{
    size_t word = width % 8 == 0 ? 8 : 1;
    size_t count = (mpz_sizeinbase(value, 2) + 8 * word - 1) / (8 * word);  /* words */
    memset(out, 0, (size_t)width);
    if (mpz_sgn(value) != 0)
        mpz_export(out + width - count * word, NULL, 1, word, 1, 0, value);
}

#define MAX_LIMBS 256 /* fields up to 16384 bits take the Montgomery path */

static mp_limb_t
load_limb(const unsigned char *in)
{
    mp_limb_t x;
    memcpy(&x, in, 8);
    return (mp_limb_t)__builtin_bswap64((unsigned long long)x); /* big-endian word to host order */
}

static void
store_limb(unsigned char *out, mp_limb_t x)
{
    unsigned long long y = __builtin_bswap64((unsigned long long)x);
    memcpy(out, &y, 8);
}

static void
load_limbs(mp_limb_t *rp, const unsigned char *in, mp_size_t n) /* field of n words, most significant first */
{
    for (mp_size_t k = 0; k < n; k++)
        rp[k] = load_limb(in + 8 * (n - 1 - k));
}

static void
store_limbs(unsigned char *out, const mp_limb_t *xp, mp_size_t n)
{
    for (mp_size_t k = 0; k < n; k++)
        store_limb(out + 8 * (n - 1 - k), xp[k]);
}

/* -p^-1 mod 2^64 for odd p0 (Newton's iteration doubles the correct low bits each time: 1, 2, 4, ..., 64). */
static mp_limb_t
negative_inverse(mp_limb_t p0)
{
    mp_limb_t x = 1;
    for (int i = 0; i < 7; i++)
        x *= 2 - p0 * x;
    return -x;
}

/* rp = up R^-1 mod p, for up < p R (2n limbs, destroyed); the REDC of Montgomery, "Modular multiplication
 * without trial division" (1985): each row clears the lowest limb and keeps its carry in the freed limb. */
static void
redc(mp_limb_t *rp, mp_limb_t *up, const mp_limb_t *pp, mp_size_t n, mp_limb_t ninv)
{
    mp_limb_t *u = up;
    for (mp_size_t j = 0; j < n; j++) {
        mp_limb_t q = u[0] * ninv;
        u[0] = mpn_addmul_1(u, pp, n, q);
        u++;
    }
    mp_limb_t carry = mpn_add_n(rp, u, up, n); /* high half + the carries of the rows: < 2p */
    if (carry || mpn_cmp(rp, pp, n) >= 0)
        mpn_sub_n(rp, rp, pp, n);
}

/* Montgomery's reduction needs p odd (p > 1) and fields of whole words: then R = 2^(64 n) > p for the n words
 * of a field, and REDC(a x) = a x R^-1 mod p holds for every stored a < R, even a >= p. */
static int
montgomery_applies(const unsigned char *modulus, Py_ssize_t width)
{
    if (width % 8 != 0 || width / 8 > MAX_LIMBS || !(modulus[width - 1] & 1))
        return 0;
    for (Py_ssize_t i = 0; i < width - 1; i++)
        if (modulus[i])
            return 1;
    return modulus[width - 1] > 1;
}

static void
multiply_montgomery(unsigned char *out, const unsigned char *in, Py_ssize_t count, Py_ssize_t width,
                    const mpz_t p, const mpz_t f)
{
    mp_size_t n = (mp_size_t)(width / 8);
    mp_limb_t pp[MAX_LIMBS], fr[MAX_LIMBS], a[MAX_LIMBS], r[MAX_LIMBS], t[2 * MAX_LIMBS];
    mpz_t x;
    mpz_init(x);
    mpz_mul_2exp(x, f, (mp_bitcnt_t)(64 * n)); /* f R mod p, once */
    mpz_mod(x, x, p);
    memset(fr, 0, sizeof(mp_limb_t) * (size_t)n);
    mpz_export(fr, NULL, -1, 8, 0, 0, x);
    memset(pp, 0, sizeof(mp_limb_t) * (size_t)n);
    mpz_export(pp, NULL, -1, 8, 0, 0, p);
    mpz_clear(x);
    mp_limb_t ninv = negative_inverse(pp[0]);
    for (Py_ssize_t i = 0; i < count; i++) {
        load_limbs(a, in + i * width, n);
        mpn_mul_n(t, a, fr, n); /* a fR < R p: REDC's precondition, even for a stored a >= p */
        redc(r, t, pp, n, ninv);
        store_limbs(out + i * width, r, n);
    }
}

static PyObject *
multiply(PyObject *self, PyObject *args)
{
    Py_buffer raw, factor, modulus;
    Py_ssize_t width;
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(args, "y*y*y*n", &raw, &factor, &modulus, &width))
        return NULL;
    if (width <= 0 || raw.len % width != 0 || factor.len != width || modulus.len != width) {
        PyErr_SetString(PyExc_ValueError, "residues, factor and modulus must be packed in width-byte fields");
        goto done;
    }
    result = PyBytes_FromStringAndSize(NULL, raw.len);
    if (result == NULL)
        goto done;
    {
        unsigned char *out = (unsigned char *)PyBytes_AS_STRING(result);
        const unsigned char *in = (const unsigned char *)raw.buf;
        Py_ssize_t n = raw.len / width, i;
        mpz_t p, f, c, t;
        mpz_inits(p, f, c, t, NULL);
        load(p, modulus.buf, width);
        load(f, factor.buf, width);
        if (mpz_sgn(p) == 0) {
            mpz_clears(p, f, c, t, NULL);
            Py_CLEAR(result);
            PyErr_SetString(PyExc_ValueError, "the modulus is zero");
            goto done;
        }
        int montgomery = montgomery_applies(modulus.buf, width);
        Py_BEGIN_ALLOW_THREADS
        if (montgomery) {
            multiply_montgomery(out, in, n, width, p, f);
        } else {
            for (i = 0; i < n; i++) {
                load(c, in + i * width, width);
                mpz_mul(t, c, f);
                mpz_mod(c, t, p);
                store(out + i * width, width, c);
            }
        }
        Py_END_ALLOW_THREADS
        mpz_clears(p, f, c, t, NULL);
    }
done:
    PyBuffer_Release(&raw);
    PyBuffer_Release(&factor);
    PyBuffer_Release(&modulus);
    return result;
}

static PyObject *
built_with(PyObject *self, PyObject *unused)
{
    return PyUnicode_FromFormat("GMP %s", gmp_version);
}

static PyMethodDef methods[] = {
    {"multiply", multiply, METH_VARARGS,
     "multiply(residues, factor, modulus, width) -> bytes: each width-byte big-endian residue times factor "
     "mod modulus, in the same layout (factor and modulus packed in width bytes too)."},
    {"built_with", built_with, METH_NOARGS, "The GMP this module runs with, e.g. 'GMP 6.2.1'."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_rowmath", NULL, -1, methods};

PyMODINIT_FUNC
PyInit__rowmath(void)
{
    return PyModule_Create(&module);
}
