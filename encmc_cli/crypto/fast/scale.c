/* scale on the archive's rows: every big-endian residue times one factor mod p, without converting the rows. */
#include "montgomery.h"

/* ---- scale on the archive's big-endian rows ----------------------------------------------------------------- */

/* the byte length of p: the narrowest rows that hold every residue */
static Py_ssize_t
significant_bytes(const uint64_t *p, Py_ssize_t n)
{
    Py_ssize_t top = n - 1;
    while (top > 0 && p[top] == 0)
        top--;
    Py_ssize_t bytes = 8 * top;
    for (uint64_t v = p[top]; v; v >>= 8)
        bytes++;
    return bytes;
}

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

/* scale_rows(raw, factor, p, mod, width) -> bytes: each width-byte big-endian residue c of raw replaced by
 * mont(c, factor) in the same layout; with factor = f R mod p (limbs, or its table: constant_at) that is c f mod p. */
INTERNAL PyObject *
scale_rows(PyObject *self, PyObject *args)
{
    Py_buffer raw, factor, p;
    Py_ssize_t width;
    PyObject *mod, *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "y*y*y*On", &raw, &factor, &p, &mod, &width))
        return NULL;
    if (!modulus_with_constants(&m, &p, mod))
        goto done;
    if (width < significant_bytes(m.p, m.n) || width > 8 * m.n || raw.len % width != 0 ||
        factor.len != 8 * m.n * (m.rows ? m.rows : 1)) {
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
        uint64_t a[8][MAX_LIMBS];
        uint64_t *ap[8];
        const uint64_t *xp[8], *fp[8];
        for (int i = 0; i < 8; i++) {
            ap[i] = a[i];
            xp[i] = a[i];
            fp[i] = f;
        }
        for (Py_ssize_t k = 0; k < count; k += 8) {
            int c = count - k < 8 ? (int)(count - k) : 8;
            for (int i = 0; i < c; i++) {
                if (words)
                    load_be_words(a[i], in + (k + i) * width, n);
                else
                    load_be(a[i], in + (k + i) * width, width, n);
            }
            constant_batch(&m, ap, xp, fp, c);
            for (int i = 0; i < c; i++) {
                if (words)
                    store_be_words(o + (k + i) * width, a[i], n);
                else
                    store_be(o + (k + i) * width, a[i], width);
            }
        }
        Py_END_ALLOW_THREADS
    }
done:
    PyBuffer_Release(&raw);
    PyBuffer_Release(&factor);
    PyBuffer_Release(&p);
    return result;
}

