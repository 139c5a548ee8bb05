/* The hot loops of encmc in C: the scale arithmetic, packed big-endian residues times one factor mod p (see
 * rowproduct.py); the fixed-base powers of the encryption randomness (see crypto/fastpath.py); and the plant
 * side's Dec+ row sums from decryption hints (see control/encrypted.py).
 *
 * Why by hand: gmpy2 offers no operation over many residues at once, so in Python every product pays for
 * conversions and an interpreter round trip (about 2.7 us per product at 2048 bits). Here the arithmetic is
 * GMP's on private buffers. No GMP function is ever called on a gmpy2 object (Dec+ only reads their limbs,
 * see there), so it does not matter that gmpy2's wheel carries its own copy of GMP.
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

/* ---- Dec+ from hints, summed by row ------------------------------------------------------------------------
 *
 * The plant side's Dec+ reads the controller's products and its own constants straight from gmpy2's mpz
 * objects: read only, through the layout gmpy2 publishes in gmpy2.h (PyObject_HEAD, mpz_t, hash), after
 * bind_mpz has checked that layout on known values. Nothing is ever written into a gmpy2 object and no GMP
 * function is called on one, so it still does not matter which copy of GMP gmpy2 carries. (Packing the
 * operands into bytes for C cost what C saved; reading them in place is what makes this pay.) */

typedef struct {
    PyObject_HEAD
    __mpz_struct z;
} MpzView;

static PyTypeObject *mpz_type = NULL;

/* The value of a non-negative mpz of at most n limbs, zero-padded to n limbs; 0 when it is not one. */
static int
read_mpz(mp_limb_t *rp, PyObject *obj, mp_size_t n)
{
    if (Py_TYPE(obj) != mpz_type)
        return 0;
    const __mpz_struct *z = &((MpzView *)obj)->z;
    if (z->_mp_size < 0 || z->_mp_size > n)
        return 0;
    memset(rp, 0, sizeof(mp_limb_t) * (size_t)n);
    if (z->_mp_size)
        memcpy(rp, z->_mp_d, sizeof(mp_limb_t) * (size_t)z->_mp_size);
    return 1;
}

static PyObject *
bind_mpz(PyObject *self, PyObject *args)
{
    PyObject *type, *probe;
    if (!PyArg_ParseTuple(args, "O!O", &PyType_Type, &type, &probe))
        return NULL;
    /* probe must be mpz(2**64 + 5): two limbs, 5 then 1, if the layout is the one this file assumes */
    if (((PyTypeObject *)type)->tp_basicsize < (Py_ssize_t)sizeof(MpzView) || Py_TYPE(probe) != (PyTypeObject *)type)
        Py_RETURN_FALSE;
    const __mpz_struct *z = &((MpzView *)probe)->z;
    if (z->_mp_size != 2 || z->_mp_alloc < 2 || z->_mp_d == NULL || z->_mp_d[0] != 5 || z->_mp_d[1] != 1)
        Py_RETURN_FALSE;
    Py_INCREF(type);
    Py_XSETREF(mpz_type, (PyTypeObject *)type);
    Py_RETURN_TRUE;
}

/* rp = REDC(a b) = a b R^-1 mod p, for a < R and b < p */
static void
montgomery_product(mp_limb_t *rp, const mp_limb_t *a, const mp_limb_t *b, const mp_limb_t *pp, mp_size_t n,
                   mp_limb_t ninv, mp_limb_t *scratch)
{
    mpn_mul_n(scratch, a, b, n);
    redc(rp, scratch, pp, n, ninv);
}

/* A signed sum of residues, kept as two non-negative (n + 1)-limb accumulators. */
static PyObject *
signed_sum(const mp_limb_t *plus, const mp_limb_t *minus, mp_size_t n)
{
    mpz_t a, b;
    mpz_inits(a, b, NULL);
    mpz_import(a, (size_t)n, -1, sizeof(mp_limb_t), 0, 0, plus);
    mpz_import(b, (size_t)n, -1, sizeof(mp_limb_t), 0, 0, minus);
    mpz_sub(a, a, b);
    char *hex = mpz_get_str(NULL, 16, a);
    mpz_clears(a, b, NULL);
    if (hex == NULL)
        return PyErr_NoMemory();
    PyObject *out = PyLong_FromString(hex, NULL, 16);
    void (*release)(void *, size_t);
    mp_get_memory_functions(NULL, NULL, &release);
    release(hex, strlen(hex) + 1);
    return out;
}

/* dec_sums(c1, c2, g_mont, h_mont, cols, column_c1, column_y, order, ends, p, q) -> (sums, mismatched) or None
 *
 * For each entry e (visited in ``order``; ``ends`` closes each group of entries that are summed together):
 * it checks c1[e] g^(-r_e) == column_c1[cols[e]] (g_mont[e] = g^(-r_e) R mod p) and, if so, adds the centred
 * Dec = c2[e] h^(-r_e) y_col(e) mod p (h_mont[e] = h^(-r_e) R^2 mod p) to its group's sum. Entries that fail
 * the check are left out of the sums and listed in ``mismatched``, for the caller to decrypt in full.
 * Returns None (the caller then takes the Python path) for anything this path does not cover: a modulus that
 * is not odd and of whole words, or an operand that is not a non-negative mpz of at most p's words. */
static PyObject *
dec_sums(PyObject *self, PyObject *args)
{
    PyObject *c1, *c2, *g_mont, *h_mont, *cols, *column_c1, *column_y, *order, *ends, *p_obj, *q_obj;
    if (!PyArg_ParseTuple(args, "O!O!O!O!O!O!O!O!O!OO", &PyList_Type, &c1, &PyList_Type, &c2,
                          &PyList_Type, &g_mont, &PyList_Type, &h_mont, &PyList_Type, &cols,
                          &PyList_Type, &column_c1, &PyList_Type, &column_y, &PyList_Type, &order,
                          &PyList_Type, &ends, &p_obj, &q_obj))
        return NULL;
    if (mpz_type == NULL || Py_TYPE(p_obj) != mpz_type || Py_TYPE(q_obj) != mpz_type)
        Py_RETURN_NONE;
    const __mpz_struct *pz = &((MpzView *)p_obj)->z;
    mp_size_t n = pz->_mp_size;
    Py_ssize_t entries = PyList_GET_SIZE(c1), columns = PyList_GET_SIZE(column_c1);
    if (n < 1 || n > MAX_LIMBS || !(pz->_mp_d[0] & 1) || (n == 1 && pz->_mp_d[0] == 1) ||
        PyList_GET_SIZE(c2) != entries || PyList_GET_SIZE(g_mont) != entries || PyList_GET_SIZE(h_mont) != entries ||
        PyList_GET_SIZE(cols) != entries || PyList_GET_SIZE(order) != entries || PyList_GET_SIZE(column_y) != columns)
        Py_RETURN_NONE;
    mp_limb_t pp[MAX_LIMBS], qq[MAX_LIMBS], a[MAX_LIMBS], b[MAX_LIMBS], x[MAX_LIMBS], t[2 * MAX_LIMBS];
    mp_limb_t plus[MAX_LIMBS + 1], minus[MAX_LIMBS + 1];
    read_mpz(pp, p_obj, n);
    if (!read_mpz(qq, q_obj, n))
        Py_RETURN_NONE;
    mp_limb_t ninv = negative_inverse(pp[0]);
    mp_limb_t *known = PyMem_Malloc(sizeof(mp_limb_t) * (size_t)(2 * n * (columns ? columns : 1)));
    PyObject *sums = PyList_New(0), *mismatched = PyList_New(0), *result = NULL;
    if (known == NULL || sums == NULL || mismatched == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t j = 0; j < columns; j++) { /* [c1 | y] of each column; an empty column is never visited */
        PyObject *cj = PyList_GET_ITEM(column_c1, j), *yj = PyList_GET_ITEM(column_y, j);
        if (cj == Py_None)
            continue;
        if (!read_mpz(known + 2 * n * j, cj, n) || !read_mpz(known + 2 * n * j + n, yj, n))
            goto fallback;
    }
    Py_ssize_t visited = 0;
    for (Py_ssize_t g = 0; g < PyList_GET_SIZE(ends); g++) {
        Py_ssize_t end = PyLong_AsSsize_t(PyList_GET_ITEM(ends, g));
        if (end < visited || end > entries)
            goto fallback;
        memset(plus, 0, sizeof(mp_limb_t) * (size_t)(n + 1));
        memset(minus, 0, sizeof(mp_limb_t) * (size_t)(n + 1));
        for (; visited < end; visited++) {
            Py_ssize_t e = PyLong_AsSsize_t(PyList_GET_ITEM(order, visited));
            Py_ssize_t j = e >= 0 && e < entries ? PyLong_AsSsize_t(PyList_GET_ITEM(cols, e)) : -1;
            if (j < 0 || j >= columns || PyList_GET_ITEM(column_c1, j) == Py_None)
                goto fallback;
            const mp_limb_t *cj = known + 2 * n * j, *yj = cj + n;
            if (!read_mpz(a, PyList_GET_ITEM(c1, e), n) || !read_mpz(b, PyList_GET_ITEM(g_mont, e), n))
                goto fallback;
            montgomery_product(x, a, b, pp, n, ninv, t); /* c1 g^-r_e: canonical, so == is exact */
            if (mpn_cmp(x, cj, n) != 0) {
                PyObject *index = PyLong_FromSsize_t(e);
                if (index == NULL || PyList_Append(mismatched, index) < 0) {
                    Py_XDECREF(index);
                    goto done;
                }
                Py_DECREF(index);
                continue;
            }
            if (!read_mpz(a, PyList_GET_ITEM(c2, e), n) || !read_mpz(b, PyList_GET_ITEM(h_mont, e), n))
                goto fallback;
            montgomery_product(x, a, b, pp, n, ninv, t); /* c2 h^-r_e R */
            montgomery_product(a, x, yj, pp, n, ninv, t); /* c2 h^-r_e y_j: Dec, in [0, p) */
            if (mpn_cmp(a, qq, n) <= 0) {
                plus[n] += mpn_add_n(plus, plus, a, n);
            } else {
                mpn_sub_n(x, pp, a, n); /* Dec - p < 0: add its magnitude p - Dec to the negative side */
                minus[n] += mpn_add_n(minus, minus, x, n);
            }
        }
        PyObject *sum = signed_sum(plus, minus, n + 1);
        if (sum == NULL || PyList_Append(sums, sum) < 0) {
            Py_XDECREF(sum);
            goto done;
        }
        Py_DECREF(sum);
    }
    if (visited != entries)
        goto fallback;
    if (PyErr_Occurred())
        goto done;
    result = PyTuple_Pack(2, sums, mismatched);
    goto done;
fallback:
    if (!PyErr_Occurred()) {
        Py_INCREF(Py_None);
        result = Py_None;
    }
done:
    PyMem_Free(known);
    Py_XDECREF(sums);
    Py_XDECREF(mismatched);
    return result;
}

/* ---- fixed-base exponentiation: the encryption randomness (g^r, h^r, h^-r) --------------------------------
 *
 * The table of fastpath.FixedBaseTable, base^(d 2^(w i)) for each w-bit digit d of row i, kept in Montgomery
 * form (x R mod p) as packed limbs: base^e is then one REDC product per non-zero digit, and a triple costs
 * no Python object until its three results are written out as big-endian fields. */

typedef struct {
    mp_size_t n;
    mp_limb_t ninv;
    mp_limb_t pp[MAX_LIMBS];
} Modulus;

/* p from a big-endian field of whole words; 0 unless p is odd, > 1 and fills n words' worth of width */
static int
load_modulus(Modulus *m, const Py_buffer *modulus)
{
    if (modulus->len % 8 != 0 || !montgomery_applies(modulus->buf, modulus->len))
        return 0;
    m->n = (mp_size_t)(modulus->len / 8);
    load_limbs(m->pp, modulus->buf, m->n);
    m->ninv = negative_inverse(m->pp[0]);
    return 1;
}

/* rp = x R mod p for x < p given in n limbs (through mpz: only at set-up and once per batch) */
static void
to_montgomery(mp_limb_t *rp, const mp_limb_t *x, const Modulus *m)
{
    mpz_t a, p;
    mpz_inits(a, p, NULL);
    mpz_import(a, (size_t)m->n, -1, sizeof(mp_limb_t), 0, 0, x);
    mpz_import(p, (size_t)m->n, -1, sizeof(mp_limb_t), 0, 0, m->pp);
    mpz_mul_2exp(a, a, (mp_bitcnt_t)(64 * m->n));
    mpz_mod(a, a, p);
    memset(rp, 0, sizeof(mp_limb_t) * (size_t)m->n);
    mpz_export(rp, NULL, -1, sizeof(mp_limb_t), 0, 0, a);
    mpz_clears(a, p, NULL);
}

static void
from_montgomery(mp_limb_t *rp, const mp_limb_t *x, const Modulus *m, mp_limb_t *scratch)
{
    memcpy(scratch, x, sizeof(mp_limb_t) * (size_t)m->n);
    memset(scratch + m->n, 0, sizeof(mp_limb_t) * (size_t)m->n);
    redc(rp, scratch, m->pp, m->n, m->ninv);
}

/* fixed_base_table(base, modulus, rows, window) -> bytes: rows x 2^window entries of n limbs */
static PyObject *
fixed_base_table(PyObject *self, PyObject *args)
{
    Py_buffer base, modulus;
    Py_ssize_t rows, window;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "y*y*nn", &base, &modulus, &rows, &window))
        return NULL;
    if (!load_modulus(&m, &modulus) || base.len != modulus.len || rows < 1 || window < 1 || window > 16) {
        PyErr_SetString(PyExc_ValueError, "fixed_base_table needs an odd modulus in whole words, a base of its "
                                          "width, rows >= 1 and 1 <= window <= 16");
        goto done;
    }
    mp_size_t n = m.n;
    Py_ssize_t digits = (Py_ssize_t)1 << window, entry = (Py_ssize_t)n * (Py_ssize_t)sizeof(mp_limb_t);
    if (rows > PY_SSIZE_T_MAX / digits / entry) {
        PyErr_SetString(PyExc_OverflowError, "table too large");
        goto done;
    }
    result = PyBytes_FromStringAndSize(NULL, rows * digits * entry);
    if (result == NULL)
        goto done;
    mp_limb_t *table = (mp_limb_t *)PyBytes_AS_STRING(result);
    mp_limb_t step[MAX_LIMBS], one[MAX_LIMBS], t[2 * MAX_LIMBS];
    load_limbs(step, base.buf, n);
    memset(one, 0, sizeof(mp_limb_t) * (size_t)n);
    one[0] = 1;
    Py_BEGIN_ALLOW_THREADS
    to_montgomery(step, step, &m);
    for (Py_ssize_t i = 0; i < rows; i++) {
        mp_limb_t *row = table + i * digits * n;
        to_montgomery(row, one, &m); /* digit 0: 1 (never multiplied in, but the layout is complete) */
        memcpy(row + n, step, sizeof(mp_limb_t) * (size_t)n);
        for (Py_ssize_t d = 2; d < digits; d++)
            montgomery_product(row + d * n, row + (d - 1) * n, step, m.pp, n, m.ninv, t);
        montgomery_product(step, row + (digits - 1) * n, step, m.pp, n, m.ninv, t); /* base^(2^(w (i+1))) */
    }
    Py_END_ALLOW_THREADS
done:
    PyBuffer_Release(&base);
    PyBuffer_Release(&modulus);
    return result;
}

/* bits [at, at + w) of a little-endian byte string (zero past its end) */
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

/* rp = base^e in Montgomery form, from the table; e little-endian, at most rows * window bits */
static void
table_power(mp_limb_t *rp, const mp_limb_t *table, Py_ssize_t rows, Py_ssize_t window, const unsigned char *e,
            Py_ssize_t len, const Modulus *m, mp_limb_t *scratch)
{
    Py_ssize_t digits = (Py_ssize_t)1 << window;
    int empty = 1;
    for (Py_ssize_t i = 0; i < rows; i++) {
        Py_ssize_t d = digit_at(e, len, i * window, window);
        if (!d)
            continue;
        const mp_limb_t *entry = table + (i * digits + d) * m->n;
        if (empty)
            memcpy(rp, entry, sizeof(mp_limb_t) * (size_t)m->n);
        else
            montgomery_product(rp, rp, entry, m->pp, m->n, m->ninv, scratch);
        empty = 0;
    }
    if (empty)
        memcpy(rp, table, sizeof(mp_limb_t) * (size_t)m->n); /* row 0, digit 0: 1 */
}

/* powers(table, modulus, rows, window, exponents, exponent_width, inverses) -> bytes
 *
 * For each exponent r (little-endian, exponent_width bytes each, at most rows * window bits): base^r mod p
 * and, with ``inverses``, base^-r mod p right after it, as big-endian fields of p's width. The inverses are
 * Montgomery's batch trick: one modular inversion for the whole batch and three products per element. */
static PyObject *
powers(PyObject *self, PyObject *args)
{
    Py_buffer table, modulus, exponents;
    Py_ssize_t rows, window, ewidth;
    int inverses;
    PyObject *result = NULL;
    mp_limb_t *work = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "y*y*nny*np", &table, &modulus, &rows, &window, &exponents, &ewidth, &inverses))
        return NULL;
    if (!load_modulus(&m, &modulus) || window < 1 || window > 16 || rows < 1 || ewidth < 1 ||
        exponents.len % ewidth != 0 || table.len != rows * ((Py_ssize_t)1 << window) * m.n * 8) {
        PyErr_SetString(PyExc_ValueError, "powers: table, modulus and exponents do not agree in size");
        goto done;
    }
    mp_size_t n = m.n;
    Py_ssize_t count = exponents.len / ewidth, field = 8 * (Py_ssize_t)n, per = inverses ? 2 : 1;
    const unsigned char *es = exponents.buf;
    for (Py_ssize_t i = 0; i < count; i++) /* an exponent longer than the table would be cut silently */
        for (Py_ssize_t bit = rows * window; bit < 8 * ewidth; bit++)
            if ((es[i * ewidth + bit / 8] >> (bit % 8)) & 1) {
                PyErr_SetString(PyExc_ValueError, "exponent longer than the table");
                goto done;
            }
    result = PyBytes_FromStringAndSize(NULL, per * count * field);
    work = PyMem_Malloc(sizeof(mp_limb_t) * (size_t)(2 * (count ? count : 1) * n));
    if (result == NULL || work == NULL) {
        Py_CLEAR(result);
        PyErr_NoMemory();
        goto done;
    }
    unsigned char *out = (unsigned char *)PyBytes_AS_STRING(result);
    const mp_limb_t *tb = table.buf;
    mp_limb_t *xs = work, *prefix = work + count * n; /* base^r and the running products, Montgomery form */
    mp_limb_t x[MAX_LIMBS], y[MAX_LIMBS], inv[MAX_LIMBS], t[2 * MAX_LIMBS];
    int invertible = 1;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < count; i++) {
        table_power(xs + i * n, tb, rows, window, es + i * ewidth, ewidth, &m, t);
        from_montgomery(y, xs + i * n, &m, t);
        store_limbs(out + per * i * field, y, n);
        if (!inverses)
            continue;
        if (i == 0)
            memcpy(prefix, xs, sizeof(mp_limb_t) * (size_t)n);
        else
            montgomery_product(prefix + i * n, prefix + (i - 1) * n, xs + i * n, m.pp, n, m.ninv, t);
    }
    if (inverses && count > 0) {
        /* inv = (prod base^r)^-1 R: the product's normal form, inverted by GMP, back to Montgomery form */
        mpz_t a, p;
        mpz_inits(a, p, NULL);
        from_montgomery(y, prefix + (count - 1) * n, &m, t);
        mpz_import(a, (size_t)n, -1, sizeof(mp_limb_t), 0, 0, y);
        mpz_import(p, (size_t)n, -1, sizeof(mp_limb_t), 0, 0, m.pp);
        invertible = mpz_invert(a, a, p); /* the base is in G: never 0 mod p, so this holds for prime p */
        memset(inv, 0, sizeof(mp_limb_t) * (size_t)n);
        if (invertible)
            mpz_export(inv, NULL, -1, sizeof(mp_limb_t), 0, 0, a);
        mpz_clears(a, p, NULL);
        to_montgomery(inv, inv, &m);
        for (Py_ssize_t i = count - 1; i >= 0; i--) {
            if (i > 0)
                montgomery_product(x, inv, prefix + (i - 1) * n, m.pp, n, m.ninv, t); /* base^-r_i */
            else
                memcpy(x, inv, sizeof(mp_limb_t) * (size_t)n);
            from_montgomery(y, x, &m, t);
            store_limbs(out + (2 * i + 1) * field, y, n);
            if (i > 0)
                montgomery_product(inv, inv, xs + i * n, m.pp, n, m.ninv, t);
        }
    }
    Py_END_ALLOW_THREADS
    if (!invertible) {
        Py_CLEAR(result);
        PyErr_SetString(PyExc_ZeroDivisionError, "powers: a power has no inverse (is the modulus prime?)");
    }
done:
    PyMem_Free(work);
    PyBuffer_Release(&table);
    PyBuffer_Release(&modulus);
    PyBuffer_Release(&exponents);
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
    {"fixed_base_table", fixed_base_table, METH_VARARGS,
     "fixed_base_table(base, modulus, rows, window) -> bytes: base^(d 2^(window i)) in Montgomery form."},
    {"powers", powers, METH_VARARGS,
     "powers(table, modulus, rows, window, exponents, exponent_width, inverses) -> bytes: base^r (and base^-r) "
     "for each little-endian exponent r, as big-endian fields of the modulus's width."},
    {"bind_mpz", bind_mpz, METH_VARARGS,
     "bind_mpz(gmpy2.mpz, mpz(2**64 + 5)) -> bool: whether dec_sums may read mpz objects (layout checked)."},
    {"dec_sums", dec_sums, METH_VARARGS,
     "dec_sums(c1, c2, g_mont, h_mont, cols, column_c1, column_y, order, ends, p, q) -> (sums, mismatched) "
     "or None: the plant side's Dec+ from hints, summed per group of entries (see the source)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_rowmath", NULL, -1, methods};

PyMODINIT_FUNC
PyInit__rowmath(void)
{
    return PyModule_Create(&module);
}
