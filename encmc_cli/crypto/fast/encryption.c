/* The encryption's arithmetic: the fixed-base powers of its randomness (g^r, h^r), the inverses of many residues
 * from one (h^-r), eq. (1) with Enc's last product for a whole array, and the hint book that Dec+ reads. */
#include "montgomery.h"

/* ---- fixed-base powers: the encryption randomness -------------------------------------------------------------
 *
 * table[i][d] = base^(d 2^(w i)) R mod p (Montgomery form), so base^e R = prod_i table[i][e_i]: one product per
 * non-zero w-bit digit of e. */

/* fixed_base_table(out, base_mont, one_mont, p, ninv, rows, window): fill out (rows x 2^window residues) */
INTERNAL PyObject *
fixed_base_table(PyObject *self, PyObject *args)
{
    Py_buffer out, base, one, p;
    unsigned long long ninv;
    int kernel;
    Py_ssize_t rows, window;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*(Ki)nn", &out, &base, &one, &p, &ninv, &kernel, &rows, &window))
        return NULL;
    if (!modulus_from(&m, &p, ninv, kernel))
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
                mont_one(&m, row + d * n, row + (d - 1) * n, step);
            mont_one(&m, step, row + (digits - 1) * n, step); /* base^(2^(w (i+1))) R */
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
INTERNAL PyObject *
powers(PyObject *self, PyObject *args)
{
    Py_buffer out, table, p, exps;
    unsigned long long ninv;
    int kernel;
    Py_ssize_t rows, window, ewidth;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*(Ki)nny*n", &out, &table, &p, &ninv, &kernel, &rows, &window, &exps, &ewidth))
        return NULL;
    if (!modulus_from(&m, &p, ninv, kernel))
        goto done;
    Py_ssize_t n = m.n, digits = (Py_ssize_t)1 << (window > 0 && window <= 16 ? window : 0);
    /* sizes compared by division first: a huge rows must not wrap the products around */
    if (window < 1 || window > 16 || rows < 1 || ewidth < 1 || exps.len % ewidth != 0 ||
        rows > PY_SSIZE_T_MAX / 16 || rows > table.len / (digits * 8 * n) ||
        table.len != rows * digits * 8 * n || ewidth > PY_SSIZE_T_MAX / 8 ||
        out.len / (8 * n) != exps.len / ewidth || out.len % (8 * n) != 0) {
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
        for (Py_ssize_t k0 = 0; k0 < count; k0 += 8) { /* eight exponents at once, digit row by digit row */
            int c = count - k0 < 8 ? (int)(count - k0) : 8, empty[8];
            for (int l = 0; l < c; l++)
                empty[l] = 1;
            for (Py_ssize_t i = 0; i < rows; i++) {
                uint64_t *op[8];
                const uint64_t *xp[8], *yp[8];
                int batch = 0;
                for (int l = 0; l < c; l++) {
                    Py_ssize_t d = digit_at(es + (k0 + l) * ewidth, ewidth, i * window, window);
                    if (!d)
                        continue;
                    uint64_t *r = o + (k0 + l) * n;
                    const uint64_t *entry = t + (i * digits + d) * n;
                    if (empty[l]) {
                        memcpy(r, entry, 8 * (size_t)n);
                        empty[l] = 0;
                    } else {
                        op[batch] = r;
                        xp[batch] = r;
                        yp[batch++] = entry;
                    }
                }
                if (batch)
                    mont_batch(&m, op, xp, yp, batch);
            }
            for (int l = 0; l < c; l++)
                if (empty[l])
                    memcpy(o + (k0 + l) * n, t, 8 * (size_t)n); /* row 0, digit 0: 1 */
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
INTERNAL PyObject *
prefix_products(PyObject *self, PyObject *args)
{
    Py_buffer out, x, p;
    unsigned long long ninv;
    int kernel;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*(Ki)", &out, &x, &p, &ninv, &kernel))
        return NULL;
    if (!modulus_from(&m, &p, ninv, kernel))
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
            mont_one(&m, o + k * n, o + (k - 1) * n, a + k * n);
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
INTERNAL PyObject *
back_substitute(PyObject *self, PyObject *args)
{
    Py_buffer out, x, prefix, inverse, p;
    unsigned long long ninv;
    int kernel;
    PyObject *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*(Ki)", &out, &x, &prefix, &inverse, &p, &ninv, &kernel))
        return NULL;
    if (!modulus_from(&m, &p, ninv, kernel))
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
            mont_one(&m, o + k * n, inv, pre + (k - 1) * n);
            mont_one(&m, inv, inv, a + k * n);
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


/* ---- encode_encrypt: eq. (1) and the last product of Enc, for a whole array --------------------------------- */

/* the Jacobi symbol (x / y) of 64-bit x and odd y > 0 (binary algorithm: reciprocity and (2 / y)) */
static int
jacobi_u64(uint64_t x, uint64_t y)
{
    int t = 1;
    x %= y;
    while (x) {
        int z = __builtin_ctzll(x);
        x >>= z;
        if ((z & 1) && ((y & 7) == 3 || (y & 7) == 5))
            t = -t;
        if ((x & 3) == 3 && (y & 3) == 3)
            t = -t;
        uint64_t r = y % x;
        y = x;
        x = r;
    }
    return y == 1 ? t : 0;
}

/* (v / p) for a signed 64-bit v (|v| < p) and the odd n-limb p: (v / p) = (-1 / p)^[v < 0] (2 / p)^e (p mod a / a)
 * times reciprocity's sign, with |v| = 2^e a, a odd; p mod a is n divisions of 128 by 64 bits */
static int
jacobi_small(int64_t v, const uint64_t *p, Py_ssize_t n)
{
    if (v == 0)
        return 0;
    uint64_t a = v < 0 ? (uint64_t)0 - (uint64_t)v : (uint64_t)v, p0 = p[0];
    int t = (v < 0 && (p0 & 3) == 3) ? -1 : 1;
    int z = __builtin_ctzll(a);
    a >>= z;
    if ((z & 1) && ((p0 & 7) == 3 || (p0 & 7) == 5))
        t = -t;
    if (a == 1)
        return t;
    if ((a & 3) == 3 && (p0 & 3) == 3)
        t = -t;
    uint64_t r = 0;
    for (Py_ssize_t i = n - 1; i >= 0; i--)
        r = (uint64_t)((((u128)r << 64) | p[i]) % a);
    return t * jacobi_u64(r, a);
}

/* v mod p as n limbs, for |v| < p */
static void
residue_of(uint64_t *r, int64_t v, const uint64_t *p, Py_ssize_t n)
{
    memset(r, 0, sizeof(uint64_t) * (size_t)n);
    if (v >= 0) {
        r[0] = (uint64_t)v;
        return;
    }
    uint64_t borrow = 0, a = (uint64_t)0 - (uint64_t)v;
    for (Py_ssize_t j = 0; j < n; j++) {
        u128 s = (u128)p[j] - (j == 0 ? a : 0) - borrow;
        r[j] = (uint64_t)s;
        borrow = (uint64_t)(s >> 64) & 1;
    }
}

/* encode_encrypt's work on buffers of ``count`` values: 1 where out holds every Enc, 0 where a value is outside
 * what this path takes (out unspecified) */
static int
encode_encrypt_core(const Modulus *m, uint64_t *o, const double *x, const double *gain, const uint64_t *tr,
                    Py_ssize_t count, int max_shift)
{
    Py_ssize_t n = m->n;
    int taken = 1;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = 0; k < count && taken; k += 8) {
        int c = count - k < 8 ? (int)(count - k) : 8;
        uint64_t *op[8], encoded[8][MAX_LIMBS];
        const uint64_t *xp[8], *yp[8];
        for (int i = 0; i < c && taken; i++) {
            double scaled = gain[k + i] * x[k + i];
            if (!(scaled > -4611686018427387904.0 && scaled < 4611686018427387904.0)) { /* 2^62; NaN too */
                taken = 0;
                break;
            }
            int64_t v = (int64_t)nearbyint(scaled), found = 0;
            int d;
            for (d = 0; d <= max_shift; d++) {
                if (jacobi_small(v + d, m->p, n) == 1) {
                    found = v + d;
                    break;
                }
                if (d && jacobi_small(v - d, m->p, n) == 1) {
                    found = v - d;
                    break;
                }
            }
            if (d > max_shift) {
                taken = 0;
                break;
            }
            uint64_t *row = o + 2 * n * (k + i);
            const uint64_t *t = tr + 3 * n * (k + i);
            memcpy(row, t, 8 * (size_t)n); /* c1 = g^r */
            residue_of(encoded[i], found, m->p, n);
            op[i] = row + n; /* c2 = mont(m, h^r R) = m h^r */
            xp[i] = encoded[i];
            yp[i] = t + n;
        }
        if (taken)
            mont_batch(m, op, xp, yp, c);
    }
    Py_END_ALLOW_THREADS
    return taken;
}

/* encode_encrypt(out, values, gains, triples, p, (ninv, kernel), max_shift, bounds=None) -> bool: Enc(γ x) of every
 * value from prepared randomness, with the encoding of encoding.encode (eq. (1)) done here: k = rint(γ x), then the
 * first of k, k+1, k-1, k+2, ... whose residue mod p is in G (Jacobi symbol 1), at most max_shift away; then
 * out[k] = (g^r, mont(m, h^r R)) from triples[k] = (g^r, h^r R, h^-r). False, with out unspecified, where a value
 * is outside what this path takes (NaN or infinite, |γ x| >= 2^62, no element within max_shift, or, with
 * ``bounds``, |x| beyond its bound): the caller then runs the reference sequence, which says what is wrong. The
 * caller makes sure that 2^62 + max_shift is below q / 2 (the plaintext space's half), so that every k taken here
 * fits. */
INTERNAL PyObject *
encode_encrypt(PyObject *self, PyObject *args)
{
    Py_buffer out, values, gains, triples, p, bounds = {0};
    unsigned long long ninv;
    int kernel, max_shift;
    PyObject *result = NULL, *bounds_obj = Py_None;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*(Ki)i|O", &out, &values, &gains, &triples, &p, &ninv, &kernel,
                          &max_shift, &bounds_obj))
        return NULL;
    if (bounds_obj != Py_None && (!native_buffer(bounds_obj, &bounds, "d") || bounds.len != values.len)) {
        result = PyBool_FromLong(0); /* bounds of another kind: the caller's reference sequence judges */
        goto done;
    }
    if (!modulus_from(&m, &p, ninv, kernel))
        goto done;
    Py_ssize_t n = m.n, count = values.len / 8;
    if (values.len % 8 || gains.len != values.len || out.len != 16 * n * count || triples.len != 24 * n * count) {
        PyErr_SetString(PyExc_ValueError, "encode_encrypt: values, gains, triples and out differ in length");
        goto done;
    }
    if (bounds.obj) { /* |x| within its bound, NaN failing, before anything is encrypted */
        const double *x = values.buf, *bound = bounds.buf;
        for (Py_ssize_t k = 0; k < count; k++)
            if (!(fabs(x[k]) <= bound[k])) {
                result = PyBool_FromLong(0);
                goto done;
            }
    }
    result = PyBool_FromLong(encode_encrypt_core(&m, out.buf, values.buf, gains.buf, triples.buf, count, max_shift));
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&values);
    PyBuffer_Release(&gains);
    PyBuffer_Release(&triples);
    PyBuffer_Release(&p);
    if (bounds.obj)
        PyBuffer_Release(&bounds);
    return result;
}

/* put_hints(table, old_keys, out, triples, n) -> list: a hint book's slot replaced (HintBook.put) by the hints of
 * ciphertexts just made by encode_encrypt: each key of old_keys removed from table where present, then, for every
 * ciphertext k, table[c1_k] = h^-r_k, both as the bytes of their n limbs (c1 is out[k][0], the hint triples[k][2]);
 * returns the new keys. */
INTERNAL PyObject *
put_hints(PyObject *self, PyObject *args)
{
    PyObject *table, *old, *keys = NULL;
    Py_buffer out, triples;
    Py_ssize_t n;
    if (!PyArg_ParseTuple(args, "O!O!y*y*n", &PyDict_Type, &table, &PyList_Type, &old, &out, &triples, &n))
        return NULL;
    Py_ssize_t count = n > 0 && n <= MAX_LIMBS ? out.len / (16 * n) : 0;
    if (n < 1 || n > MAX_LIMBS || out.len != 16 * n * count || triples.len != 24 * n * count) {
        PyErr_SetString(PyExc_ValueError, "put_hints: out and triples differ in count or width");
        goto done;
    }
    for (Py_ssize_t k = 0; k < PyList_GET_SIZE(old); k++) {
        if (PyDict_DelItem(table, PyList_GET_ITEM(old, k)) < 0) {
            if (!PyErr_ExceptionMatches(PyExc_KeyError))
                goto done;
            PyErr_Clear();
        }
    }
    keys = PyList_New(count);
    if (keys == NULL)
        goto done;
    const char *o = out.buf, *t = triples.buf;
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *key = PyBytes_FromStringAndSize(o + 16 * n * k, 8 * n);
        PyObject *hint = key ? PyBytes_FromStringAndSize(t + 8 * n * (3 * k + 2), 8 * n) : NULL;
        if (hint == NULL || PyDict_SetItem(table, key, hint) < 0) {
            Py_XDECREF(key);
            Py_XDECREF(hint);
            Py_CLEAR(keys);
            goto done;
        }
        Py_DECREF(hint);
        PyList_SET_ITEM(keys, k, key); /* the list takes the reference */
    }
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&triples);
    return keys;
}

