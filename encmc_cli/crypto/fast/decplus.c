/* The plant side's arithmetic: the checks of residues, Dec+ from hints summed by groups of entries, and the
 * whole usual step of Dec+ in one call (dec_plus_psi). */
#include "montgomery.h"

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
INTERNAL PyObject *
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

/* ---- Dec+ from hints, summed by groups of entries (with the GIL held: its index arrays are checked once and
 * read throughout) -------------------------------------------------------------- */

/* whether cols (one per entry, each below columns), order (a permutation of the entries) and ends (groups, each
 * within 0..entries) are a valid plan; an exception set if not */
static int
plan_valid(const int64_t *cols, Py_ssize_t columns, const int64_t *order, const int64_t *ends, Py_ssize_t entries,
           Py_ssize_t groups)
{
    if (!indices_within(cols, entries, columns, "cols") || !indices_within(order, entries, entries, "order") ||
        !indices_within(ends, groups, entries + 1, "ends"))
        return 0;
    /* order must visit every entry once: a repeat would sum an entry twice and leave another out */
    unsigned char seen_small[256], *seen = entries <= 256 ? seen_small : PyMem_Malloc((size_t)entries);
    int repeated = 0;
    if (seen == NULL) {
        PyErr_NoMemory();
        return 0;
    }
    memset(seen, 0, (size_t)(entries <= 256 ? 256 : entries));
    for (Py_ssize_t k = 0; k < entries && !repeated; k++)
        repeated = seen[order[k]]++ != 0;
    if (seen != seen_small)
        PyMem_Free(seen);
    if (repeated) {
        PyErr_SetString(PyExc_ValueError, "the Dec+ plan: order repeats an entry");
        return 0;
    }
    Py_ssize_t visited = 0;
    for (Py_ssize_t gi = 0; gi < groups; gi++) {
        if (ends[gi] < visited) {
            PyErr_SetString(PyExc_ValueError, "the Dec+ plan: ends must not decrease");
            return 0;
        }
        visited = ends[gi];
    }
    if (visited != entries) {
        PyErr_SetString(PyExc_ValueError, "the Dec+ plan: the groups do not cover every entry");
        return 0;
    }
    return 1;
}

/* eq. (2)'s centring of a residue y in [0, p): its magnitude, y itself or (y above q, negative) p - y written
 * into ``scratch`` (n limbs); *negative says which */
static const uint64_t *
centred_magnitude(const uint64_t *y, const uint64_t *p, const uint64_t *q, Py_ssize_t n, uint64_t *scratch,
                  int *negative)
{
    *negative = compare(y, q, n) > 0;
    if (!*negative)
        return y;
    uint64_t borrow = 0;
    for (Py_ssize_t t = 0; t < n; t++) {
        u128 s = (u128)p[t] - y[t] - borrow;
        scratch[t] = (uint64_t)s;
        borrow = (uint64_t)(s >> 64) & 1;
    }
    return scratch;
}

/* dec_sums' work on a valid plan (plan_valid): the number of entries that failed the check, or -1 (no memory,
 * an exception set). */
static Py_ssize_t
dec_sums_core(const Modulus *m, const uint64_t *c, const uint64_t *g, const uint64_t *h, const int64_t *col,
              const uint64_t *k1, const uint64_t *ky, const int64_t *ord, const int64_t *end, Py_ssize_t entries,
              Py_ssize_t groups, const uint64_t *qq, uint64_t *pl, uint64_t *mi, unsigned char *bad)
{
    Py_ssize_t n = m->n, visited = 0, failed = 0;
    memset(pl, 0, 8 * (size_t)groups * (size_t)(n + 1));
    memset(mi, 0, 8 * (size_t)groups * (size_t)(n + 1));
    memset(bad, 0, (size_t)entries);
    /* the products first, eight entries at a time: the check c1 g^-r_e (canonical, so == is exact), then
     * c2 h^-r_e R and Dec = c2 h^-r_e y for the entries that pass it */
    uint64_t *dec = PyMem_Malloc(8 * (size_t)n * (size_t)(entries ? entries : 1));
    if (dec == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t e0 = 0; e0 < entries; e0 += 8) {
        int cnt = entries - e0 < 8 ? (int)(entries - e0) : 8, ok = 0;
        uint64_t *op[8];
        const uint64_t *xp[8], *yp[8];
        Py_ssize_t passed[8];
        for (int i = 0; i < cnt; i++) {
            op[i] = dec + (e0 + i) * n;
            xp[i] = c + 2 * (e0 + i) * n;
            yp[i] = constant_at(m, g, e0 + i);
        }
        constant_batch(m, op, xp, yp, cnt);
        for (int i = 0; i < cnt; i++) {
            Py_ssize_t e = e0 + i;
            if (memcmp(dec + e * n, k1 + col[e] * n, 8 * (size_t)n) != 0) {
                bad[e] = 1;
                failed++;
            } else {
                passed[ok++] = e;
            }
        }
        for (int i = 0; i < ok; i++) {
            op[i] = dec + passed[i] * n;
            xp[i] = c + (2 * passed[i] + 1) * n;
            yp[i] = constant_at(m, h, passed[i]);
        }
        if (ok)
            constant_batch(m, op, xp, yp, ok);
        for (int i = 0; i < ok; i++) {
            xp[i] = op[i];
            yp[i] = ky + col[passed[i]] * n;
        }
        if (ok)
            mont_batch(m, op, xp, yp, ok);
    }
    for (Py_ssize_t gi = 0; gi < groups; gi++) {
        uint64_t *sp = pl + gi * (n + 1), *sm = mi + gi * (n + 1);
        for (; visited < end[gi]; visited++) {
            Py_ssize_t e = ord[visited];
            if (bad[e])
                continue;
            uint64_t x[MAX_LIMBS], carry = 0;
            int negative; /* Dec - p < 0: its magnitude p - Dec goes to the negative side */
            const uint64_t *add = centred_magnitude(dec + e * n, m->p, qq, n, x, &negative);
            uint64_t *acc = negative ? sm : sp;
            for (Py_ssize_t t = 0; t < n; t++) {
                u128 s = (u128)acc[t] + add[t] + carry;
                acc[t] = (uint64_t)s;
                carry = (uint64_t)(s >> 64);
            }
            acc[n] += carry;
        }
    }
    PyMem_Free(dec);
    return failed;
}

/* whether a magnitude of up to 128 bits is at most q (n limbs) */
static int
within(u128 mag, const uint64_t *q, Py_ssize_t n)
{
    for (Py_ssize_t t = n - 1; t >= 2; t--)
        if (q[t])
            return 1; /* q has more than 128 bits */
    if (n == 1)
        return (mag >> 64) == 0 && (uint64_t)mag <= q[0];
    u128 top = ((u128)q[1] << 64) | q[0];
    return mag <= top;
}

/* dec_plus_psi's check and sums: 0 where every entry's c2 is the honest one, c2(Enc(Φ_e)) times its column's c2
 * as sent (mont(col_c2, phi_c2[e]) with phi_c2[e] = c2(Enc(Φ_e)) R as a constant: one product an entry, against
 * the two of a decryption), and every phi_code[e] col_code[col[e]] within q (so that it is the centred Dec of that
 * honest product, exactly); then that integer, Dec, is added to its group (as dec_sums_core adds). 1 where any
 * entry is otherwise (nothing the caller may use). */
static int
honest_sums_core(const Modulus *m, const uint64_t *c, const uint64_t *phi_c2, const int64_t *col,
                 const uint64_t *col_c2, const int64_t *ord, const int64_t *end, Py_ssize_t entries,
                 Py_ssize_t groups, const uint64_t *qq, uint64_t *pl, uint64_t *mi, const int64_t *phi_code,
                 const int64_t *col_code)
{
    Py_ssize_t n = m->n, visited = 0;
    uint64_t honest[8 * MAX_LIMBS];
    for (Py_ssize_t e0 = 0; e0 < entries; e0 += 8) {
        int cnt = entries - e0 < 8 ? (int)(entries - e0) : 8;
        uint64_t *op[8];
        const uint64_t *xp[8], *yp[8];
        for (int i = 0; i < cnt; i++) {
            op[i] = honest + i * n;
            xp[i] = col_c2 + col[e0 + i] * n;
            yp[i] = constant_at(m, phi_c2, e0 + i);
        }
        constant_batch(m, op, xp, yp, cnt);
        if (memcmp(honest, c + e0 * n, 8 * (size_t)n * (size_t)cnt) != 0)
            return 1;
    }
    memset(pl, 0, 8 * (size_t)groups * (size_t)(n + 1));
    memset(mi, 0, 8 * (size_t)groups * (size_t)(n + 1));
    for (Py_ssize_t gi = 0; gi < groups; gi++) {
        uint64_t *sp = pl + gi * (n + 1), *sm = mi + gi * (n + 1);
        for (; visited < end[gi]; visited++) {
            Py_ssize_t e = ord[visited];
            __int128 v = (__int128)phi_code[e] * col_code[col[e]];
            u128 mag = v < 0 ? (u128)0 - (u128)v : (u128)v;
            if (!within(mag, qq, n)) /* beyond q, the honest product's centred Dec is not this integer */
                return 1;
            /* the magnitude's two limbs (one where n is 1: within() held it to 64 bits), then the carry */
            uint64_t *acc = v < 0 ? sm : sp, carry = 0;
            for (Py_ssize_t t = 0; t < n; t++) {
                uint64_t limb = t == 0 ? (uint64_t)mag : t == 1 ? (uint64_t)(mag >> 64) : 0;
                if (t >= 2 && !carry)
                    break;
                u128 s = (u128)acc[t] + limb + carry;
                acc[t] = (uint64_t)s;
                carry = (uint64_t)(s >> 64);
            }
            acc[n] += carry;
        }
    }
    return 0;
}

/* dec_sums(products, g_mont, h_mont, cols, column_c1, column_y, order, ends, p, q, mod, plus, minus, mismatch)
 *   -> number of entries that failed the check
 *
 * products: E ciphertexts (c1, c2); g_mont[e] = g^-r_e R, h_mont[e] = h^-r_e R^2 (mod p), or their tables where mod
 * gives table rows; cols[e] entry e's
 * column; column_c1[j] the c1 that column j's ciphertext has (as the plant side knows it) and column_y[j] its
 * c1^-s. For each entry e, visited in ``order`` and summed in groups closed by ``ends``: if mont(c1_e, g_mont[e])
 * = c1_e g^-r_e equals column_c1[cols[e]], its Dec = mont(mont(c2_e, h_mont[e]), y) = c2_e h^-r_e y is centred
 * (above q: minus p) and added to its group (plus and minus: G x (n + 1) limbs, the positive and the negative
 * magnitudes); otherwise mismatch[e] = 1 and the entry is left out, for the caller to decrypt in full. */
INTERNAL PyObject *
dec_sums(PyObject *self, PyObject *args)
{
    Py_buffer prod, gm, hm, cols, cc1, cy, order, ends, p, q, plus, minus, mism;
    PyObject *mod, *result = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*y*Ow*w*w*", &prod, &gm, &hm, &cols, &cc1, &cy, &order, &ends,
                          &p, &q, &mod, &plus, &minus, &mism))
        return NULL;
    if (!modulus_with_constants(&m, &p, mod))
        goto done;
    Py_ssize_t n = m.n, entries = constants(&gm, &m, "g_mont"), columns = residues(&cc1, &m, "column_c1");
    if (entries < 0 || columns < 0)
        goto done;
    Py_ssize_t groups = ends.len / 8;
    if (prod.len != 16 * n * entries || hm.len != gm.len || cy.len != cc1.len || q.len != p.len ||
        mism.len != entries || plus.len != groups * 8 * (n + 1) || minus.len != plus.len || ends.len % 8) {
        PyErr_SetString(PyExc_ValueError, "dec_sums: sizes do not agree");
        goto done;
    }
    if (cols.len != 8 * entries || order.len != 8 * entries) {
        PyErr_SetString(PyExc_ValueError, "dec_sums: cols and order need one int64 per entry");
        goto done;
    }
    if (!plan_valid(cols.buf, columns, order.buf, ends.buf, entries, groups))
        goto done;
    {
        Py_ssize_t failed = dec_sums_core(&m, prod.buf, gm.buf, hm.buf, cols.buf, cc1.buf, cy.buf, order.buf,
                                          ends.buf, entries, groups, q.buf, plus.buf, minus.buf, mism.buf);
        if (failed >= 0)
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

/* sums_to_floats' work: 0 (out holds ψ), 1 or 2 (out untouched); rows already checked against rows_out */
static int
sums_core(const uint64_t *pl, const uint64_t *mi, Py_ssize_t w, const double *gain, const int64_t *row,
          Py_ssize_t groups, uint64_t limit, double *psi, Py_ssize_t rows_out)
{
    for (Py_ssize_t g = 0; g < groups; g++) { /* every sum checked before ψ is touched */
        const uint64_t *a = pl + g * w, *b = mi + g * w;
        uint64_t high = 0;
        for (Py_ssize_t t = 1; t < w; t++)
            high |= a[t] | b[t];
        if (high || a[0] >> 63 || b[0] >> 63)
            return 2;
        int64_t s = (int64_t)a[0] - (int64_t)b[0];
        if ((uint64_t)(s < 0 ? -s : s) > limit)
            return 1;
    }
    for (Py_ssize_t r = 0; r < rows_out; r++)
        psi[r] = 0.0;
    for (Py_ssize_t g = 0; g < groups; g++)
        psi[row[g]] += (double)((int64_t)pl[g * w] - (int64_t)mi[g * w]) / gain[g];
    return 0;
}

/* sums_to_floats(plus, minus, gains, rows, limit, out) -> int: the end of Dec+ (RowSums.finish) on dec_sums'
 * output, for sums that fit 63 bits: each group's sum s = plus - minus, refused beyond limit, then
 * out[rows[g]] += s / gains[g] in the order of the groups (out starts at zero: np.bincount's order, so the
 * result is the reference's bit for bit: a 63-bit integer converts to the nearest double as Python's float()
 * does; with positive gains, as the plant side requires, no quotient is -0.0, where 0.0 + q would differ).
 * Returns 0 when out holds ψ, 1 where a |sum| exceeds limit, 2 where a sum does not fit 63 bits: the caller
 * then takes the reference path on the same sums (which refuses, or converts wider integers). */
INTERNAL PyObject *
sums_to_floats(PyObject *self, PyObject *args)
{
    Py_buffer plus, minus, gains, rows, out;
    unsigned long long limit;
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(args, "y*y*y*y*Kw*", &plus, &minus, &gains, &rows, &limit, &out))
        return NULL;
    Py_ssize_t groups = gains.len / 8, rows_out = out.len / 8;
    if (gains.len % 8 || out.len % 8 || rows.len != gains.len || minus.len != plus.len || groups == 0 ||
        plus.len % (8 * groups) || plus.len == 0) {
        PyErr_SetString(PyExc_ValueError, "sums_to_floats: sizes do not agree");
        goto done;
    }
    if (indices(&rows, rows_out, "rows") != groups)
        goto done;
    result = PyLong_FromLong(sums_core(plus.buf, minus.buf, plus.len / (8 * groups), gains.buf, rows.buf, groups,
                                       limit, out.buf, rows_out));
done:
    PyBuffer_Release(&plus);
    PyBuffer_Release(&minus);
    PyBuffer_Release(&gains);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&out);
    return result;
}

/* ---- dec_plus_psi: the plant side's whole usual step of Dec+ in one call ------------------------------------
 *
 * Why: at small keys the products cost less than the interpreter's work around them (about 40 calls of checks,
 * look-ups and conversions per arm and step), so the step that finds nothing wrong is done here at once. It
 * decides only that it is that step: anything else (a check failing, a hint missing, a re-randomized product, a
 * sum wider than 63 bits, a ψ beyond its bound) returns False with nothing changed, and the caller runs the
 * reference sequence (roles/plant.py), which says what is wrong or computes the rarer cases. So this is a
 * shortcut to exactly the reference's ψ, never a second set of rules. */

/* a C-contiguous buffer of native 8-byte items of the kind ``kinds`` names ("d": float64; "LQ": uint64), or 0
 * with no exception (what came from outside is not of that kind) */
INTERNAL int
native_buffer(PyObject *obj, Py_buffer *b, const char *kinds)
{
    if (PyObject_GetBuffer(obj, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    const char *f = b->format ? b->format : "B";
    if (*f == '@' || *f == '=')
        f++;
    if (b->itemsize != 8 || f[0] == '\0' || f[1] != '\0' || strchr(kinds, f[0]) == NULL) {
        PyBuffer_Release(b);
        return 0;
    }
    return 1;
}

/* the centred integer of a residue y in [0, p) (y above q: y - p) into *v, or 0 where it does not fit 63 bits */
static int
centred_int64(const uint64_t *y, const uint64_t *p, const uint64_t *q, Py_ssize_t n, int64_t *v)
{
    uint64_t scratch[MAX_LIMBS];
    int negative;
    const uint64_t *mag = centred_magnitude(y, p, q, n, scratch, &negative);
    uint64_t high = 0;
    for (Py_ssize_t t = 1; t < n; t++)
        high |= mag[t];
    if (high || mag[0] >> 63)
        return 0;
    *v = negative ? -(int64_t)mag[0] : (int64_t)mag[0];
    return 1;
}

/* dec_plus_psi(products, gains, bits, plan_gains, plan_bits, phi_c2, cols, columns, phi_codes, r2, hints,
 *              order, ends, group_gains, group_rows, p, q, mod, log2_q, n_cols, bounds, psi) -> bool
 *
 * True with psi = ψ where the products are the usual step's and exactly Enc(Φ) ⊗ Enc(ξ) of this step: the
 * second components of E products ((E, n) uint64, every one in 1..p-1) whose gains and magnitude bounds
 * (float64) are plan_gains and plan_bits exactly (those of the last products checked and decrypted here, for
 * which the plan of order, ends, group_gains and group_rows was made); ``columns`` holds the ciphertext the
 * plant side sent in each used column of ξ this step ((used, 2, n)), whose c1 must be in ``hints`` (a dict of c1
 * limbs as bytes -> c1^-s limbs as bytes). Each product's c1 is c1(Enc(Φ_e)) times its column's c1 as sent (the
 * controller side sends none), so for that c1 the honest c2 is c2(Enc(Φ_e)) times the column's c2, and each c2
 * must be that, exactly (phi_c2[e] = c2(Enc(Φ_e)) R, as constants): the outcome depends on what the controller
 * side sent, never on the plaintexts. The honest product's Dec is then phi_codes[e] times its column's plaintext
 * integer (Dec of the column's ciphertext, c2 y = mont(mont(c2, r2), y), which must fit 63 bits), within q, or
 * the reference decides. Then every group's sum within 63 bits and within 2^ceil(max bits) n_cols, and every
 * |ψ_r| <= bounds[r]. False otherwise, with psi unspecified. An exception only where the plant side's own arrays
 * disagree (a bug, not an input). */
INTERNAL PyObject *
dec_plus_psi(PyObject *self, PyObject *args)
{
    Py_buffer prod = {0}, gains = {0}, bits = {0}, bounds = {0}, pgain, pbits, phi2, cols, columns, codes, r2, order,
              ends, ggain, grow, p, q, out;
    PyObject *prod_obj, *gains_obj, *bits_obj, *bounds_obj, *hints, *mod, *result = NULL;
    int usual = 0;
    double log2_q;
    Py_ssize_t n_cols;
    uint64_t *work = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "OOOy*y*y*y*y*y*y*O!y*y*y*y*y*y*OdnOw*", &prod_obj, &gains_obj, &bits_obj, &pgain,
                          &pbits, &phi2, &cols, &columns, &codes, &r2, &PyDict_Type, &hints, &order, &ends, &ggain,
                          &grow, &p, &q, &mod, &log2_q, &n_cols, &bounds_obj, &out))
        return NULL;
    if (!modulus_with_constants(&m, &p, mod))
        goto done;
    Py_ssize_t n = m.n, entries = constants(&phi2, &m, "phi_c2"), used = columns.len / (16 * n), groups = ends.len / 8,
               rows_out = out.len / 8;
    if (entries < 0)
        goto done;
    if (cols.len != 8 * entries || order.len != 8 * entries || columns.len % (16 * n) ||
        codes.len != 8 * entries || r2.len != 8 * n || ends.len % 8 || pgain.len != 8 * entries ||
        pbits.len != pgain.len || ggain.len != 8 * groups || grow.len != ggain.len || q.len != p.len ||
        out.len % 8 || groups == 0 || entries == 0 || n_cols < 0) {
        PyErr_SetString(PyExc_ValueError, "dec_plus_psi: the plant side's arrays do not agree in size");
        goto done;
    }
    if (!plan_valid(cols.buf, used, order.buf, ends.buf, entries, groups) ||
        !indices_within(grow.buf, groups, rows_out, "rows"))
        goto done;
    /* the bounds on ψ (the plant side's, but a public attribute: of another kind, the reference judges), then
     * what came from the controller side: its shape, kinds, components, gains and bounds */
    if (!native_buffer(bounds_obj, &bounds, "d") || bounds.len != out.len ||
        !native_buffer(prod_obj, &prod, "LQ") || prod.len != 8 * n * entries ||
        !native_buffer(gains_obj, &gains, "d") || gains.len != pgain.len ||
        !native_buffer(bits_obj, &bits, "d") || bits.len != pgain.len ||
        memcmp(gains.buf, pgain.buf, (size_t)pgain.len) != 0 || memcmp(bits.buf, pbits.buf, (size_t)pbits.len) != 0)
        goto decided;
    {
        const uint64_t *c = prod.buf;
        for (Py_ssize_t k = 0; k < entries; k++) { /* every component in 1..p-1 */
            const uint64_t *v = c + k * n;
            uint64_t any = 0;
            for (Py_ssize_t j = 0; j < n; j++)
                any |= v[j];
            if (!any || compare(v, m.p, n) >= 0)
                goto decided;
        }
        const double *b = bits.buf, *gain = gains.buf;
        double largest = b[0], low = gain[0], high = gain[0];
        for (Py_ssize_t e = 0; e < entries; e++) { /* NaN anywhere fails, as NumPy's max and min propagate it */
            if (b[e] != b[e] || gain[e] != gain[e])
                goto decided;
            largest = b[e] > largest ? b[e] : largest;
            low = gain[e] < low ? gain[e] : low;
            high = gain[e] > high ? gain[e] : high;
        }
        if (!(largest >= 0 && largest < log2_q && low > 0 && high < INFINITY))
            goto decided;
        /* the largest |row sum| within the products' magnitude bounds, capped as the caller caps it */
        double top = ceil(largest);
        uint64_t limit = UINT64_MAX;
        if (top < 64) {
            u128 wide = ((u128)1 << (int)top) * (u128)n_cols;
            limit = wide > UINT64_MAX ? UINT64_MAX : (uint64_t)wide;
        }
        size_t w = (size_t)(n + 1);
        work = PyMem_Malloc(8 * (3 * (size_t)used * (size_t)n + 2 * (size_t)groups * w + (size_t)used + 2 * (size_t)n));
        if (work == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        uint64_t *sent = work, *ys = sent + used * n, *col_c2 = ys + used * n, *plus = col_c2 + used * n,
                 *minus = plus + groups * w, *scratch = minus + groups * w, *col_dec = scratch + n;
        int64_t *col_code = (int64_t *)(col_dec + n);
        const uint64_t *col_ct = columns.buf;
        for (Py_ssize_t k = 0; k < used; k++) { /* each used column's c1 as sent, its hint c1^-s and its plaintext */
            memcpy(sent + k * n, col_ct + 2 * k * n, 8 * (size_t)n);
            PyObject *key = PyBytes_FromStringAndSize((const char *)(sent + k * n), 8 * n);
            if (key == NULL)
                goto done;
            PyObject *hint = PyDict_GetItemWithError(hints, key); /* borrowed */
            Py_DECREF(key);
            if (hint == NULL) {
                if (PyErr_Occurred())
                    goto done;
                goto decided;
            }
            if (!PyBytes_Check(hint) || PyBytes_GET_SIZE(hint) != 8 * n)
                goto decided;
            memcpy(ys + k * n, PyBytes_AS_STRING(hint), 8 * (size_t)n);
            memcpy(col_c2 + k * n, col_ct + (2 * k + 1) * n, 8 * (size_t)n);
            mont_one(&m, scratch, col_ct + (2 * k + 1) * n, r2.buf); /* c2 R */
            mont_one(&m, col_dec, scratch, ys + k * n);            /* c2 c1^-s = Dec */
            /* 0 is never an honest plaintext (nor a hint): with it every product would decrypt to 0 */
            if (!centred_int64(col_dec, m.p, q.buf, n, col_code + k) || col_code[k] == 0)
                goto decided;
        }
        int failed = honest_sums_core(&m, c, phi2.buf, cols.buf, col_c2, order.buf, ends.buf, entries, groups,
                                      q.buf, plus, minus, codes.buf, col_code);
        if (failed || sums_core(plus, minus, (Py_ssize_t)w, ggain.buf, grow.buf, groups, limit, out.buf, rows_out))
            goto decided;
        const double *psi = out.buf, *bound = bounds.buf;
        for (Py_ssize_t r = 0; r < rows_out; r++)
            if (!(fabs(psi[r]) <= bound[r]))
                goto decided;
        usual = 1;
    }
decided:
    result = PyBool_FromLong(usual);
done:
    PyMem_Free(work);
    if (prod.obj)
        PyBuffer_Release(&prod);
    if (gains.obj)
        PyBuffer_Release(&gains);
    if (bits.obj)
        PyBuffer_Release(&bits);
    PyBuffer_Release(&pgain);
    PyBuffer_Release(&pbits);
    PyBuffer_Release(&phi2);
    PyBuffer_Release(&cols);
    PyBuffer_Release(&columns);
    PyBuffer_Release(&codes);
    PyBuffer_Release(&r2);
    PyBuffer_Release(&order);
    PyBuffer_Release(&ends);
    PyBuffer_Release(&ggain);
    PyBuffer_Release(&grow);
    PyBuffer_Release(&p);
    PyBuffer_Release(&q);
    if (bounds.obj)
        PyBuffer_Release(&bounds);
    PyBuffer_Release(&out);
    return result;
}

