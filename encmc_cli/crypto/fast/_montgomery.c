/* Montgomery arithmetic on fixed-width residues: the hot loops of encmc, with nothing but a C compiler.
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
 * was as fast as GMP's mpn_mul_n followed by an mpn_addmul_1 reduction at 32 limbs on this project's machine
 * (benchmarks/README.md). The limb count is a compile-time constant for the common key sizes so the compiler
 * unrolls the inner loops; other sizes take the same code with a run-time count.
 *
 * mont(a, b) = a b R^-1 mod p with R = 2^(64 n), for a < R and b < p; the result is always < p (canonical), so
 * results compare with memcmp. The final subtraction is branch-free. The table look-ups of the fixed-base powers
 * are not: they index by digits of the secret randomness, which a process sharing this machine's cache could
 * time (the plant side is trusted hardware in this system's model; see limbs.py).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

typedef unsigned __int128 u128;

#define MAX_LIMBS 256 /* up to 16384-bit moduli */

/* t = a b R^-1 mod p (CIOS). n may be a constant at the call site: the function is inlined and unrolled. */
static inline __attribute__((always_inline)) void
mont_mul_n(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *restrict p, uint64_t ninv,
           const int n)
{
    uint64_t t[MAX_LIMBS + 2];
    for (int j = 0; j < n + 2; j++)
        t[j] = 0;
    for (int i = 0; i < n; i++) {
        uint64_t carry = 0, bi = b[i];
        for (int j = 0; j < n; j++) {
            u128 s = (u128)a[j] * bi + t[j] + carry;
            t[j] = (uint64_t)s;
            carry = (uint64_t)(s >> 64);
        }
        u128 s = (u128)t[n] + carry;
        t[n] = (uint64_t)s;
        t[n + 1] = (uint64_t)(s >> 64);
        uint64_t m = t[0] * ninv; /* t + m p is divisible by 2^64 */
        s = (u128)m * p[0] + t[0];
        carry = (uint64_t)(s >> 64);
        for (int j = 1; j < n; j++) {
            s = (u128)m * p[j] + t[j] + carry;
            t[j - 1] = (uint64_t)s;
            carry = (uint64_t)(s >> 64);
        }
        s = (u128)t[n] + carry;
        t[n - 1] = (uint64_t)s;
        t[n] = t[n + 1] + (uint64_t)(s >> 64);
    }
    /* t < 2p: subtract p unless that borrows, choosing by mask rather than by branch */
    uint64_t d[MAX_LIMBS], borrow = 0;
    for (int j = 0; j < n; j++) {
        u128 s = (u128)t[j] - p[j] - borrow;
        d[j] = (uint64_t)s;
        borrow = (uint64_t)(s >> 64) & 1;
    }
    uint64_t keep_t = (uint64_t)0 - (uint64_t)((t[n] == 0) & (borrow == 1));
    for (int j = 0; j < n; j++)
        r[j] = (t[j] & keep_t) | (d[j] & ~keep_t);
}

/* The specialized products are also compiled for x86-64-v3 (mulx, adx) and picked at load time where glibc's
 * ifunc can pick: 10-20 % faster at 32 limbs on the project's machine, and no build flag that would tie the
 * binary to the CPU it was built on. */
#if defined(__x86_64__) && defined(__GLIBC__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11
#define CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define CLONES
#endif

typedef void (*MulFn)(uint64_t *, const uint64_t *, const uint64_t *, const uint64_t *, uint64_t, int);

#define SPECIALIZED(N)                                                                                           \
    CLONES static void mont_mul_##N(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *p, uint64_t ninv, \
                             int n)                                                                              \
    {                                                                                                            \
        (void)n;                                                                                                 \
        mont_mul_n(r, a, b, p, ninv, N);                                                                         \
    }
SPECIALIZED(2)
SPECIALIZED(4)
SPECIALIZED(8)
SPECIALIZED(16)
SPECIALIZED(32)
SPECIALIZED(48)
SPECIALIZED(64)

CLONES static void
mont_mul_any(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *p, uint64_t ninv, int n)
{
    mont_mul_n(r, a, b, p, ninv, n);
}

static MulFn
mul_for(Py_ssize_t n)
{
    switch (n) {
    case 2: return mont_mul_2;
    case 4: return mont_mul_4;
    case 8: return mont_mul_8;
    case 16: return mont_mul_16;
    case 32: return mont_mul_32;
    case 48: return mont_mul_48;
    case 64: return mont_mul_64;
    default: return mont_mul_any;
    }
}

/* ---- argument handling -------------------------------------------------------------------------------------- */

typedef struct {
    Py_ssize_t n;   /* limbs per residue */
    uint64_t ninv;  /* -p^-1 mod 2^64 */
    const uint64_t *p;
    MulFn mul;
} Modulus;

/* p as n limbs (a buffer of n uint64, odd, > 1) and ninv; 0 with an exception set otherwise */
static int
modulus_from(Modulus *m, Py_buffer *p, unsigned long long ninv)
{
    Py_ssize_t n = p->len / 8;
    const uint64_t *pp = p->buf;
    if (p->len % 8 != 0 || n < 1 || n > MAX_LIMBS || !(pp[0] & 1) || (n == 1 && pp[0] == 1) ||
        (uint64_t)(pp[0] * (uint64_t)ninv) != (uint64_t)-1) {
        PyErr_SetString(PyExc_ValueError, "the modulus must be odd, > 1, of at most 256 limbs, with ninv = -1/p");
        return 0;
    }
    m->n = n;
    m->ninv = (uint64_t)ninv;
    m->p = pp;
    m->mul = mul_for(n);
    return 1;
}

/* a buffer of whole residues of m->n limbs: their count, or -1 with an exception set */
static Py_ssize_t
residues(const Py_buffer *b, const Modulus *m, const char *what)
{
    Py_ssize_t row = 8 * m->n;
    if (b->len % row != 0) {
        PyErr_Format(PyExc_ValueError, "%s is not a whole number of %zd-limb residues", what, m->n);
        return -1;
    }
    return b->len / row;
}

/* an index buffer (int64): its length, or -1 with an exception set if an index is outside [0, bound) */
static Py_ssize_t
indices(const Py_buffer *b, Py_ssize_t bound, const char *what)
{
    if (b->len % 8 != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be int64", what);
        return -1;
    }
    const int64_t *ix = b->buf;
    Py_ssize_t count = b->len / 8;
    for (Py_ssize_t k = 0; k < count; k++)
        if (ix[k] < 0 || ix[k] >= bound) {
            PyErr_Format(PyExc_IndexError, "%s[%zd] = %lld is outside 0..%zd", what, k, (long long)ix[k], bound - 1);
            return -1;
        }
    return count;
}

/* ---- mul: the ⊗ of whole arrays --------------------------------------------------------------------------- */

/* mul(out, a, b, p, ninv, ia, ib): out[k] = mont(a[ia[k]], b[ib[k]]) for every k; ia / ib may be None (then k
 * itself). b's residues must be below p (they are the constants: Enc(Φ) in Montgomery form, R^2, a factor). */
static PyObject *
mul(PyObject *self, PyObject *args)
{
    Py_buffer out, a, b, p, ia = {0}, ib = {0};
    unsigned long long ninv;
    PyObject *ia_obj, *ib_obj, *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*KOO", &out, &a, &b, &p, &ninv, &ia_obj, &ib_obj))
        return NULL;
    if ((ia_obj != Py_None && PyObject_GetBuffer(ia_obj, &ia, PyBUF_SIMPLE) < 0) ||
        (ib_obj != Py_None && PyObject_GetBuffer(ib_obj, &ib, PyBUF_SIMPLE) < 0))
        goto done;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    Py_ssize_t count = residues(&out, &m, "out"), na = residues(&a, &m, "a"), nb = residues(&b, &m, "b");
    if (count < 0 || na < 0 || nb < 0)
        goto done;
    Py_ssize_t ka = ia.buf ? indices(&ia, na, "ia") : na, kb = ib.buf ? indices(&ib, nb, "ib") : nb;
    if (ka < 0 || kb < 0)
        goto done;
    if (ka != count || kb != count) {
        PyErr_SetString(PyExc_ValueError, "mul: the operands and the output differ in length");
        goto done;
    }
    {
        uint64_t *o = out.buf;
        const uint64_t *x = a.buf, *y = b.buf;
        const int64_t *ja = ia.buf, *jb = ib.buf;
        Py_ssize_t n = m.n;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < count; k++)
            m.mul(o + k * n, x + (ja ? ja[k] : k) * n, y + (jb ? jb[k] : k) * n, m.p, m.ninv, (int)n);
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&a);
    PyBuffer_Release(&b);
    PyBuffer_Release(&p);
    if (ia.buf)
        PyBuffer_Release(&ia);
    if (ib.buf)
        PyBuffer_Release(&ib);
    return result;
}

/* ---- scale on the archive's big-endian rows ----------------------------------------------------------------- */

static void
load_be(uint64_t *r, const unsigned char *in, Py_ssize_t width, Py_ssize_t n)
{
    memset(r, 0, sizeof(uint64_t) * (size_t)n);
    for (Py_ssize_t i = 0; i < width; i++) /* byte i from the end is bits 8i.. */
        r[i / 8] |= (uint64_t)in[width - 1 - i] << (8 * (i % 8));
}

static void
store_be(unsigned char *out, const uint64_t *x, Py_ssize_t width)
{
    for (Py_ssize_t i = 0; i < width; i++)
        out[width - 1 - i] = (unsigned char)(x[i / 8] >> (8 * (i % 8)));
}

static void
load_be_words(uint64_t *r, const unsigned char *in, Py_ssize_t n)
{
    for (Py_ssize_t k = 0; k < n; k++) {
        uint64_t w;
        memcpy(&w, in + 8 * (n - 1 - k), 8);
        r[k] = __builtin_bswap64(w);
    }
}

static void
store_be_words(unsigned char *out, const uint64_t *x, Py_ssize_t n)
{
    for (Py_ssize_t k = 0; k < n; k++) {
        uint64_t w = __builtin_bswap64(x[k]);
        memcpy(out + 8 * (n - 1 - k), &w, 8);
    }
}

/* scale_rows(raw, factor, p, ninv, width) -> bytes: each width-byte big-endian residue c of raw replaced by
 * mont(c, factor) in the same layout; with factor = f R mod p (limbs) that is c f mod p. */
static PyObject *
scale_rows(PyObject *self, PyObject *args)
{
    Py_buffer raw, factor, p;
    unsigned long long ninv;
    Py_ssize_t width;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "y*y*y*Kn", &raw, &factor, &p, &ninv, &width))
        return NULL;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    if (width < 1 || width > 8 * m.n || raw.len % width != 0 || factor.len != 8 * m.n) {
        PyErr_SetString(PyExc_ValueError, "scale_rows: rows, factor and modulus do not agree in width");
        goto done;
    }
    result = PyBytes_FromStringAndSize(NULL, raw.len);
    if (result == NULL)
        goto done;
    {
        unsigned char *o = (unsigned char *)PyBytes_AS_STRING(result);
        const unsigned char *in = raw.buf;
        const uint64_t *f = factor.buf;
        Py_ssize_t count = raw.len / width, n = m.n;
        int words = width == 8 * n;
        Py_BEGIN_ALLOW_THREADS
        uint64_t a[MAX_LIMBS], r[MAX_LIMBS];
        for (Py_ssize_t k = 0; k < count; k++) {
            if (words)
                load_be_words(a, in + k * width, n);
            else
                load_be(a, in + k * width, width, n);
            m.mul(r, a, f, m.p, m.ninv, (int)n);
            if (words)
                store_be_words(o + k * width, r, n);
            else
                store_be(o + k * width, r, width);
        }
        Py_END_ALLOW_THREADS
    }
done:
    PyBuffer_Release(&raw);
    PyBuffer_Release(&factor);
    PyBuffer_Release(&p);
    return result;
}

/* ---- fixed-base powers: the encryption randomness -------------------------------------------------------------
 *
 * table[i][d] = base^(d 2^(w i)) R mod p (Montgomery form), so base^e R = prod_i table[i][e_i]: one product per
 * non-zero w-bit digit of e. */

/* fixed_base_table(out, base_mont, one_mont, p, ninv, rows, window): fill out (rows x 2^window residues) */
static PyObject *
fixed_base_table(PyObject *self, PyObject *args)
{
    Py_buffer out, base, one, p;
    unsigned long long ninv;
    Py_ssize_t rows, window;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*Knn", &out, &base, &one, &p, &ninv, &rows, &window))
        return NULL;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    Py_ssize_t n = m.n, digits = (Py_ssize_t)1 << (window > 0 && window <= 16 ? window : 0);
    if (window < 1 || window > 16 || rows < 1 || base.len != 8 * n || one.len != 8 * n ||
        out.len / (8 * n) / digits != rows || out.len != rows * digits * 8 * n) {
        PyErr_SetString(PyExc_ValueError, "fixed_base_table: sizes do not agree");
        goto done;
    }
    {
        uint64_t *t = out.buf, step[MAX_LIMBS];
        memcpy(step, base.buf, 8 * (size_t)n);
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < rows; i++) {
            uint64_t *row = t + i * digits * n;
            memcpy(row, one.buf, 8 * (size_t)n);
            memcpy(row + n, step, 8 * (size_t)n);
            for (Py_ssize_t d = 2; d < digits; d++)
                m.mul(row + d * n, row + (d - 1) * n, step, m.p, m.ninv, (int)n);
            m.mul(step, row + (digits - 1) * n, step, m.p, m.ninv, (int)n); /* base^(2^(w (i+1))) R */
        }
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&base);
    PyBuffer_Release(&one);
    PyBuffer_Release(&p);
    return result;
}

/* bits [at, at + w) of a little-endian byte string */
static Py_ssize_t
digit_at(const unsigned char *e, Py_ssize_t len, Py_ssize_t at, Py_ssize_t w)
{
    Py_ssize_t value = 0;
    for (Py_ssize_t k = 0; k < w; k++) {
        Py_ssize_t bit = at + k;
        if (bit / 8 < len && (e[bit / 8] >> (bit % 8)) & 1)
            value |= (Py_ssize_t)1 << k;
    }
    return value;
}

/* powers(out, table, p, ninv, rows, window, exponents, ewidth): out[k] = base^e_k R mod p for each exponent
 * (little-endian, ewidth bytes each, at most rows * window bits) */
static PyObject *
powers(PyObject *self, PyObject *args)
{
    Py_buffer out, table, p, exps;
    unsigned long long ninv;
    Py_ssize_t rows, window, ewidth;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*Knny*n", &out, &table, &p, &ninv, &rows, &window, &exps, &ewidth))
        return NULL;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    Py_ssize_t n = m.n, digits = (Py_ssize_t)1 << (window > 0 && window <= 16 ? window : 0);
    if (window < 1 || window > 16 || rows < 1 || ewidth < 1 || exps.len % ewidth != 0 ||
        table.len != rows * digits * 8 * n || out.len != exps.len / ewidth * 8 * n) {
        PyErr_SetString(PyExc_ValueError, "powers: table, exponents and output do not agree in size");
        goto done;
    }
    const unsigned char *es = exps.buf;
    Py_ssize_t count = exps.len / ewidth;
    for (Py_ssize_t k = 0; k < count; k++) /* an exponent longer than the table would be cut silently */
        for (Py_ssize_t bit = rows * window; bit < 8 * ewidth; bit++)
            if ((es[k * ewidth + bit / 8] >> (bit % 8)) & 1) {
                PyErr_SetString(PyExc_ValueError, "exponent longer than the table");
                goto done;
            }
    {
        uint64_t *o = out.buf;
        const uint64_t *t = table.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < count; k++) {
            uint64_t *r = o + k * n;
            int empty = 1;
            for (Py_ssize_t i = 0; i < rows; i++) {
                Py_ssize_t d = digit_at(es + k * ewidth, ewidth, i * window, window);
                if (!d)
                    continue;
                const uint64_t *entry = t + (i * digits + d) * n;
                if (empty)
                    memcpy(r, entry, 8 * (size_t)n);
                else
                    m.mul(r, r, entry, m.p, m.ninv, (int)n);
                empty = 0;
            }
            if (empty)
                memcpy(r, t, 8 * (size_t)n); /* row 0, digit 0: 1 */
        }
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&table);
    PyBuffer_Release(&p);
    PyBuffer_Release(&exps);
    return result;
}

/* prefix_products(out, x, p, ninv): out[0] = x[0], out[k] = mont(out[k-1], x[k]) (Montgomery form throughout:
 * the running products of Montgomery's batch inversion) */
static PyObject *
prefix_products(PyObject *self, PyObject *args)
{
    Py_buffer out, x, p;
    unsigned long long ninv;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*K", &out, &x, &p, &ninv))
        return NULL;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    Py_ssize_t count = residues(&x, &m, "x");
    if (count < 0)
        goto done;
    if (out.len != x.len) {
        PyErr_SetString(PyExc_ValueError, "prefix_products: output and input differ in length");
        goto done;
    }
    {
        uint64_t *o = out.buf;
        const uint64_t *a = x.buf;
        Py_ssize_t n = m.n;
        if (count)
            memcpy(o, a, 8 * (size_t)n);
        for (Py_ssize_t k = 1; k < count; k++)
            m.mul(o + k * n, o + (k - 1) * n, a + k * n, m.p, m.ninv, (int)n);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&x);
    PyBuffer_Release(&p);
    return result;
}

/* back_substitute(out, x, prefix, inverse, p, ninv): out[k] = x[k]^-1 (Montgomery form) from the running products
 * and inverse = (prod x)^-1 in Montgomery form: three products per element instead of one inversion each */
static PyObject *
back_substitute(PyObject *self, PyObject *args)
{
    Py_buffer out, x, prefix, inverse, p;
    unsigned long long ninv;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*K", &out, &x, &prefix, &inverse, &p, &ninv))
        return NULL;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    Py_ssize_t count = residues(&x, &m, "x");
    if (count < 0)
        goto done;
    if (out.len != x.len || prefix.len != x.len || inverse.len != 8 * m.n) {
        PyErr_SetString(PyExc_ValueError, "back_substitute: sizes do not agree");
        goto done;
    }
    {
        uint64_t *o = out.buf, inv[MAX_LIMBS];
        const uint64_t *a = x.buf, *pre = prefix.buf;
        Py_ssize_t n = m.n;
        memcpy(inv, inverse.buf, 8 * (size_t)n);
        for (Py_ssize_t k = count - 1; k > 0; k--) {
            m.mul(o + k * n, inv, pre + (k - 1) * n, m.p, m.ninv, (int)n);
            m.mul(inv, inv, a + k * n, m.p, m.ninv, (int)n);
        }
        if (count)
            memcpy(o, inv, 8 * (size_t)n);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&x);
    PyBuffer_Release(&prefix);
    PyBuffer_Release(&inverse);
    PyBuffer_Release(&p);
    return result;
}

/* ---- checks ------------------------------------------------------------------------------------------------- */

static int
compare(const uint64_t *a, const uint64_t *b, Py_ssize_t n) /* -1, 0, 1 as a <, ==, > b */
{
    for (Py_ssize_t k = n - 1; k >= 0; k--)
        if (a[k] != b[k])
            return a[k] < b[k] ? -1 : 1;
    return 0;
}

/* first_outside(x, p) -> the index of the first residue not in 1..p-1, or -1 */
static PyObject *
first_outside(PyObject *self, PyObject *args)
{
    Py_buffer x, p;
    if (!PyArg_ParseTuple(args, "y*y*", &x, &p))
        return NULL;
    Py_ssize_t n = p.len / 8, found = -1;
    if (n < 1 || p.len % 8 || x.len % (8 * n)) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&p);
        PyErr_SetString(PyExc_ValueError, "first_outside: residues and modulus differ in width");
        return NULL;
    }
    const uint64_t *a = x.buf, *pp = p.buf;
    for (Py_ssize_t k = 0; k < x.len / (8 * n) && found < 0; k++) {
        const uint64_t *v = a + k * n;
        int zero = 1;
        for (Py_ssize_t j = 0; j < n; j++)
            zero &= v[j] == 0;
        if (zero || compare(v, pp, n) >= 0)
            found = k;
    }
    PyBuffer_Release(&x);
    PyBuffer_Release(&p);
    return PyLong_FromSsize_t(found);
}

/* ---- Dec+ from hints, summed by groups of entries --------------------------------------------------------------
 *
 * dec_sums(products, g_mont, h_mont, cols, column_c1, column_y, order, ends, p, q, ninv, plus, minus, mismatch)
 *   -> number of entries that failed the check
 *
 * products: E ciphertexts (c1, c2); g_mont[e] = g^-r_e R, h_mont[e] = h^-r_e R^2 (mod p); cols[e] entry e's
 * column; column_c1[j] the c1 that column j's ciphertext has (as the plant side knows it) and column_y[j] its
 * c1^-s. For each entry e, visited in ``order`` and summed in groups closed by ``ends``: if mont(c1_e, g_mont[e])
 * = c1_e g^-r_e equals column_c1[cols[e]], its Dec = mont(mont(c2_e, h_mont[e]), y) = c2_e h^-r_e y is centred
 * (above q: minus p) and added to its group (plus and minus: G x (n + 1) limbs, the positive and the negative
 * magnitudes); otherwise mismatch[e] = 1 and the entry is left out, for the caller to decrypt in full. */
static PyObject *
dec_sums(PyObject *self, PyObject *args)
{
    Py_buffer prod, gm, hm, cols, cc1, cy, order, ends, p, q, plus, minus, mism;
    unsigned long long ninv;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*y*Kw*w*w*", &prod, &gm, &hm, &cols, &cc1, &cy, &order, &ends, &p,
                          &q, &ninv, &plus, &minus, &mism))
        return NULL;
    if (!modulus_from(&m, &p, ninv))
        goto done;
    Py_ssize_t n = m.n, entries = residues(&gm, &m, "g_mont"), columns = residues(&cc1, &m, "column_c1");
    if (entries < 0 || columns < 0)
        goto done;
    Py_ssize_t groups = ends.len / 8;
    if (prod.len != 2 * gm.len || hm.len != gm.len || cy.len != cc1.len || q.len != p.len ||
        mism.len != entries || plus.len != groups * 8 * (n + 1) || minus.len != plus.len) {
        PyErr_SetString(PyExc_ValueError, "dec_sums: sizes do not agree");
        goto done;
    }
    if (indices(&cols, columns, "cols") != entries || indices(&order, entries, "order") != entries ||
        indices(&ends, entries + 1, "ends") != groups)
        goto done;
    {
        const uint64_t *c = prod.buf, *g = gm.buf, *h = hm.buf, *k1 = cc1.buf, *ky = cy.buf, *qq = q.buf;
        const int64_t *col = cols.buf, *ord = order.buf, *end = ends.buf;
        uint64_t *pl = plus.buf, *mi = minus.buf;
        unsigned char *bad = mism.buf;
        Py_ssize_t visited = 0, failed = 0;
        memset(pl, 0, (size_t)plus.len);
        memset(mi, 0, (size_t)minus.len);
        memset(bad, 0, (size_t)entries);
        for (Py_ssize_t gi = 0; gi < groups; gi++) {
            if (end[gi] < visited) {
                PyErr_SetString(PyExc_ValueError, "dec_sums: ends must not decrease");
                goto done;
            }
            uint64_t *sp = pl + gi * (n + 1), *sm = mi + gi * (n + 1);
            for (; visited < end[gi]; visited++) {
                Py_ssize_t e = ord[visited], j = col[e];
                uint64_t x[MAX_LIMBS], y[MAX_LIMBS];
                m.mul(x, c + 2 * e * n, g + e * n, m.p, m.ninv, (int)n); /* c1 g^-r_e: canonical, so == is exact */
                if (memcmp(x, k1 + j * n, 8 * (size_t)n) != 0) {
                    bad[e] = 1;
                    failed++;
                    continue;
                }
                m.mul(x, c + (2 * e + 1) * n, h + e * n, m.p, m.ninv, (int)n); /* c2 h^-r_e R */
                m.mul(y, x, ky + j * n, m.p, m.ninv, (int)n);                   /* c2 h^-r_e y: Dec, in [0, p) */
                uint64_t *acc = sp, carry = 0;
                const uint64_t *add = y;
                if (compare(y, qq, n) > 0) { /* Dec - p < 0: add the magnitude p - Dec to the negative side */
                    uint64_t borrow = 0;
                    for (Py_ssize_t t = 0; t < n; t++) {
                        u128 s = (u128)m.p[t] - y[t] - borrow;
                        x[t] = (uint64_t)s;
                        borrow = (uint64_t)(s >> 64) & 1;
                    }
                    acc = sm;
                    add = x;
                }
                for (Py_ssize_t t = 0; t < n; t++) {
                    u128 s = (u128)acc[t] + add[t] + carry;
                    acc[t] = (uint64_t)s;
                    carry = (uint64_t)(s >> 64);
                }
                acc[n] += carry;
            }
        }
        if (visited != entries) {
            PyErr_SetString(PyExc_ValueError, "dec_sums: the groups do not cover every entry");
            goto done;
        }
        result = PyLong_FromSsize_t(failed);
    }
done:
    PyBuffer_Release(&prod);
    PyBuffer_Release(&gm);
    PyBuffer_Release(&hm);
    PyBuffer_Release(&cols);
    PyBuffer_Release(&cc1);
    PyBuffer_Release(&cy);
    PyBuffer_Release(&order);
    PyBuffer_Release(&ends);
    PyBuffer_Release(&p);
    PyBuffer_Release(&q);
    PyBuffer_Release(&plus);
    PyBuffer_Release(&minus);
    PyBuffer_Release(&mism);
    return result;
}

static PyMethodDef methods[] = {
    {"mul", mul, METH_VARARGS,
     "mul(out, a, b, p, ninv, ia, ib): out[k] = a[ia[k]] b[ib[k]] R^-1 mod p (ia, ib: int64 or None)."},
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
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_montgomery",
                                    "Montgomery arithmetic on fixed-width limb buffers (see limbs.py).", -1, methods};

PyMODINIT_FUNC
PyInit__montgomery(void)
{
    return PyModule_Create(&module);
}
