/* What the parts of _montgomery (kernels.c, encryption.c, decplus.c, scale.c, _montgomery.c) share: the types of a
 * modulus and of its product kernels, the argument checks of limb buffers, and each part's functions of the
 * module. Everything here is internal to the extension (hidden from other shared objects). */
#ifndef ENCMC_MONTGOMERY_H
#define ENCMC_MONTGOMERY_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__GNUC__) && !defined(_WIN32)
#define INTERNAL __attribute__((visibility("hidden")))
#else
#define INTERNAL
#endif

typedef unsigned __int128 u128;

#define MAX_LIMBS 256 /* up to 16384-bit moduli */

/* limbs of a per digit of a product by a constant's table (kernels.c derives it) */
#define FIXED_DIGIT 4

/* r = mont(a, b) for n-limb residues: a kernel (kernels.c) */
typedef void (*MulFn)(uint64_t *, const uint64_t *, const uint64_t *, const uint64_t *, uint64_t, int);
typedef MulFn FixedFn; /* the same arguments, b being the constant's table */

typedef struct {
    Py_ssize_t n;   /* 64-bit limbs per residue */
    uint64_t ninv;  /* -p^-1 mod 2^64 */
    const uint64_t *p;
    MulFn mul;
    int kernel;     /* 0: scalar CIOS, R = 2^(64 n); 1: AVX-512 IFMA, eight products at once, R = 2^(52 L) */
    int L;          /* 52-bit limbs per residue (kernel 1) */
    int extra;      /* 52 L - 64 n (kernel 1): what a scalar product divides by in addition, to share R */
    Py_ssize_t rows; /* the constants' form: 0, residues; else tables of ``rows`` residues (products by a constant) */
    FixedFn fixed;
} Modulus;

/* the constant k of a buffer of constants: a residue, or its table */
static inline const uint64_t *
constant_at(const Modulus *m, const uint64_t *base, Py_ssize_t k)
{
    return base + k * m->n * (m->rows ? m->rows : 1);
}

/* ---- kernels.c ------------------------------------------------------------------------------------------- */

/* the kernels this CPU runs, once at import */
INTERNAL void detect_cpu(void);
/* p as n limbs with ninv and a kernel (modulus_with_constants: given as a (ninv, kernel[, table rows]) tuple): 1,
 * or 0 with an exception set */
INTERNAL int modulus_from(Modulus *m, Py_buffer *p, unsigned long long ninv, int kernel);
INTERNAL int modulus_with_constants(Modulus *m, Py_buffer *p, PyObject *mod);
/* products in the kernel's R: one; k <= 8 (eight lanes at once on IFMA); k <= 8 by constants (constant_at) */
INTERNAL void mont_one(const Modulus *m, uint64_t *r, const uint64_t *a, const uint64_t *b);
INTERNAL void mont_batch(const Modulus *m, uint64_t *const *out, const uint64_t *const *a, const uint64_t *const *b,
                         int k);
INTERNAL void constant_batch(const Modulus *m, uint64_t *const *out, const uint64_t *const *a,
                             const uint64_t *const *b, int k);
/* buffers checked: whole constants, whole residues, int64 indices below bound (-1 / 0 with an exception set) */
INTERNAL Py_ssize_t constants(const Py_buffer *b, const Modulus *m, const char *what);
INTERNAL Py_ssize_t residues(const Py_buffer *b, const Modulus *m, const char *what);
INTERNAL int indices_within(const int64_t *ix, Py_ssize_t count, Py_ssize_t bound, const char *what);
INTERNAL Py_ssize_t indices(const Py_buffer *b, Py_ssize_t bound, const char *what);
INTERNAL PyObject *kernels(PyObject *self, PyObject *unused);
INTERNAL PyObject *scalar_products(PyObject *self, PyObject *args);
INTERNAL PyObject *mul(PyObject *self, PyObject *args);

/* ---- encryption.c ------------------------------------------------------------------------------------------ */

INTERNAL PyObject *fixed_base_table(PyObject *self, PyObject *args);
INTERNAL PyObject *powers(PyObject *self, PyObject *args);
INTERNAL PyObject *prefix_products(PyObject *self, PyObject *args);
INTERNAL PyObject *back_substitute(PyObject *self, PyObject *args);
INTERNAL PyObject *encode_encrypt(PyObject *self, PyObject *args);
INTERNAL PyObject *put_hints(PyObject *self, PyObject *args);

/* ---- decplus.c --------------------------------------------------------------------------------------------- */

/* a C-contiguous buffer of native 8-byte items of a kind ("d": float64; "LQ": uint64), or 0 with no exception */
INTERNAL int native_buffer(PyObject *obj, Py_buffer *b, const char *kinds);
INTERNAL PyObject *first_outside(PyObject *self, PyObject *args);
INTERNAL PyObject *dec_sums(PyObject *self, PyObject *args);
INTERNAL PyObject *sums_to_floats(PyObject *self, PyObject *args);
INTERNAL PyObject *dec_plus_psi(PyObject *self, PyObject *args);

/* ---- scale.c ----------------------------------------------------------------------------------------------- */

INTERNAL PyObject *scale_rows(PyObject *self, PyObject *args);

#endif
