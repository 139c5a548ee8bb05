/* The product kernels: Montgomery products (CIOS in C, the same rows with two carry chains in assembly, eight at
 * once with AVX-512 IFMA, products by a constant from its table), the choice among them for a modulus, and the ⊗
 * of whole arrays (mul). See _montgomery.c for the representation and montgomery.h for what the other parts use. */
#include "montgomery.h"

/* r = t - p unless that borrows (t < 2p, n + 1 limbs), choosing by mask rather than by branch */
static inline __attribute__((always_inline)) void
subtract_unless_below(uint64_t *r, const uint64_t *t, const uint64_t *restrict p, const int n)
{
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
    subtract_unless_below(r, t, p, n);
}

/* The specialized products are also compiled for x86-64-v3 (mulx, adx) and picked at load time where glibc's
 * ifunc can pick: 10-20 % faster at 32 limbs on the project's machine, and no build flag that would tie the
 * binary to the CPU it was built on. */
#if defined(__x86_64__) && defined(__GLIBC__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11
#define CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define CLONES
#endif


/* KIND_N: the inline KIND_n for N limbs (unrolled); KIND_any: for any n */
#define SPECIALIZED(KIND, N)                                                                                     \
    CLONES static void KIND##_##N(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *p,          \
                                  uint64_t ninv, int n)                                                          \
    {                                                                                                            \
        (void)n;                                                                                                 \
        KIND##_n(r, a, b, p, ninv, N);                                                                           \
    }
#define ANY_WIDTH(KIND)                                                                                          \
    CLONES static void KIND##_any(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *p,          \
                                  uint64_t ninv, int n)                                                          \
    {                                                                                                            \
        KIND##_n(r, a, b, p, ninv, n);                                                                           \
    }
SPECIALIZED(mont_mul, 2)
SPECIALIZED(mont_mul, 4)
SPECIALIZED(mont_mul, 8)
SPECIALIZED(mont_mul, 16)
SPECIALIZED(mont_mul, 32)
SPECIALIZED(mont_mul, 48)
SPECIALIZED(mont_mul, 64)
ANY_WIDTH(mont_mul)

/* ---- the same CIOS product with two carry chains (mulx, adcx, adox) ------------------------------------------
 *
 * Why: in C, each limb of a CIOS row is one chain of additions through the carry flag (t[j] + lo + carry, then
 * the high word), so the rows run at the latency of that chain, not at the multiplier's rate. BMI2's mulx leaves
 * the flags alone and ADX's adcx / adox add through the carry and the overflow flag separately: the low words of
 * a row go through one chain and the high words through the other, as in Intel's "New instructions supporting
 * large integer arithmetic" (Gopal et al., 2012) and GMP's mul_basecase for such CPUs. No compiler emits this from
 * C, hence the inline assembly. (How much faster depends on the CPU: one that renames the carry and the overflow
 * flag apart runs both chains at once; AMD's Zen 3 makes each adcx wait for the adox before it.) Row i of the
 * product (t has n + 2 limbs, as in mont_mul_n):
 *   phase 1: t += a b_i         limb j: t_j += lo(a_j b_i) [CF] + hi(a_(j-1) b_i) [OF]
 *   phase 2: t = (t + m p) / 2^64, m = t_0 ninv:
 *            limb j >= 1 goes to t_(j-1) = t_j + lo(m p_j) [CF] + hi(m p_(j-1)) [OF]
 * The high words alternate between r9 and r10 (the one of limb j - 1 is still needed while limb j's is made).
 * Results equal mont_mul_n's bit for bit (tests/crypto/test_limbs.py runs both on every width). */
#if defined(__x86_64__) && defined(__GNUC__)
#define HAVE_ADX 1
#include <cpuid.h>

#define ADX_PHASE1(j, HI, HI_BEFORE)                                                                            \
    "mulx 8*(" #j ")(%[a]), %%r11, %%" HI "\n\t"                                                                \
    "mov 8*(" #j ")(%[t]), %%rax\n\t"                                                                           \
    "adcx %%r11, %%rax\n\t"                                                                                     \
    "adox %%" HI_BEFORE ", %%rax\n\t"                                                                           \
    "mov %%rax, 8*(" #j ")(%[t])\n\t"
#define ADX_PHASE2(j, HI, HI_BEFORE)                                                                            \
    "mulx 8*(" #j ")(%[p]), %%r11, %%" HI "\n\t"                                                                \
    "mov 8*(" #j ")(%[t]), %%rax\n\t"                                                                           \
    "adcx %%r11, %%rax\n\t"                                                                                     \
    "adox %%" HI_BEFORE ", %%rax\n\t"                                                                           \
    "mov %%rax, 8*(" #j "-1)(%[t])\n\t"
/* four limbs from j (a multiple of 4): even limbs leave their high word in r9 in phase 1, in r10 in phase 2 */
#define ADX_PHASE1_4(j)                                                                                         \
    ADX_PHASE1(j, "r9", "r10") ADX_PHASE1(j + 1, "r10", "r9") ADX_PHASE1(j + 2, "r9", "r10")                    \
        ADX_PHASE1(j + 3, "r10", "r9")
#define ADX_PHASE2_4(j)                                                                                         \
    ADX_PHASE2(j, "r10", "r9") ADX_PHASE2(j + 1, "r9", "r10") ADX_PHASE2(j + 2, "r10", "r9")                    \
        ADX_PHASE2(j + 3, "r9", "r10")
#define ADX_PHASE1_16(j) ADX_PHASE1_4(j) ADX_PHASE1_4(j + 4) ADX_PHASE1_4(j + 8) ADX_PHASE1_4(j + 12)
#define ADX_PHASE2_16(j) ADX_PHASE2_4(j) ADX_PHASE2_4(j + 4) ADX_PHASE2_4(j + 8) ADX_PHASE2_4(j + 12)
/* the rows of n limbs, n a multiple of 4; phase 2's limbs 1-3 follow limb 0, which the row does first */
#define ADX_ROW1_4 ADX_PHASE1_4(0)
#define ADX_ROW1_8 ADX_ROW1_4 ADX_PHASE1_4(4)
#define ADX_ROW1_16 ADX_PHASE1_16(0)
#define ADX_ROW1_32 ADX_ROW1_16 ADX_PHASE1_16(16)
#define ADX_ROW1_48 ADX_ROW1_32 ADX_PHASE1_16(32)
#define ADX_ROW1_64 ADX_ROW1_48 ADX_PHASE1_16(48)
#define ADX_ROW2_4 ADX_PHASE2(1, "r9", "r10") ADX_PHASE2(2, "r10", "r9") ADX_PHASE2(3, "r9", "r10")
#define ADX_ROW2_8 ADX_ROW2_4 ADX_PHASE2_4(4)
#define ADX_ROW2_16 ADX_ROW2_8 ADX_PHASE2_4(8) ADX_PHASE2_4(12)
#define ADX_ROW2_32 ADX_ROW2_16 ADX_PHASE2_16(16)
#define ADX_ROW2_48 ADX_ROW2_32 ADX_PHASE2_16(32)
#define ADX_ROW2_64 ADX_ROW2_48 ADX_PHASE2_16(48)

/* the last limb (n - 1, odd) left its high word in r10 in phase 1 and in r9 in phase 2 (ADX_ROW1_END, ADX_ROW2) */
/* phase 1's end: t_n += CF + OF + the high word, then rax = CF + OF (what goes above t_n) */
#define ADX_ROW1_END(N)                                                                                         \
    "mov $0, %%r11d\n\t"                                                                                        \
    "mov 8*" #N "(%[t]), %%rax\n\t"                                                                             \
    "adcx %%r11, %%rax\n\t"                                                                                     \
    "adox %%r10, %%rax\n\t"                                                                                     \
    "mov %%rax, 8*" #N "(%[t])\n\t"                                                                             \
    "mov $0, %%eax\n\t"                                                                                         \
    "adcx %%r11, %%rax\n\t"                                                                                     \
    "adox %%r11, %%rax\n\t"
/* phase 2 (a reduction row): t_(n-1) = t_n + CF + OF + the high word; CF and OF are left for what is above */
#define ADX_ROW2(N)                                                                                             \
    "mov (%[t]), %%rdx\n\t" /* m = t_0 ninv */                                                                  \
    "imul %[ninv], %%rdx\n\t"                                                                                   \
    "xor %%r11d, %%r11d\n\t"                                                                                    \
    "mulx (%[p]), %%r11, %%r10\n\t"                                                                             \
    "mov (%[t]), %%rax\n\t"                                                                                     \
    "adcx %%r11, %%rax\n\t" /* 0, and its carry */                                                              \
    ADX_ROW2_##N "mov $0, %%r11d\n\t"                                                                           \
    "mov 8*" #N "(%[t]), %%rax\n\t"                                                                             \
    "adcx %%r11, %%rax\n\t"                                                                                     \
    "adox %%r9, %%rax\n\t"                                                                                      \
    "mov %%rax, 8*" #N "-8(%[t])\n\t"
#define ADX_PRODUCT(N)                                                                                          \
    static void adx_mul_##N(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *p, uint64_t ninv, \
                            int n)                                                                              \
    {                                                                                                           \
        (void)n;                                                                                                \
        uint64_t t[N + 2];                                                                                      \
        memset(t, 0, sizeof t);                                                                                 \
        for (int i = 0; i < N; i++)                                                                             \
            __asm__ volatile("xor %%r10d, %%r10d\n\t" /* the high word before limb 0; clears CF and OF */       \
                             "mov %[bi], %%rdx\n\t" ADX_ROW1_##N ADX_ROW1_END(N)                                \
                             "mov %%rax, 8*" #N "+8(%[t])\n\t" /* t_(n+1) = CF + OF */                          \
                             ADX_ROW2(N) "mov 8*" #N "+8(%[t]), %%rax\n\t"                                      \
                             "adcx %%r11, %%rax\n\t"                                                            \
                             "adox %%r11, %%rax\n\t"                                                            \
                             "mov %%rax, 8*" #N "(%[t])\n\t"                                                    \
                             :                                                                                  \
                             : [a] "r"(a), [t] "r"(t), [p] "r"(p), [bi] "r"(b[i]), [ninv] "r"(ninv)             \
                             : "rax", "rdx", "r9", "r10", "r11", "cc", "memory");                               \
        subtract_unless_below(r, t, p, N);                                                                      \
    }
ADX_PRODUCT(4)
ADX_PRODUCT(8)
ADX_PRODUCT(16)
ADX_PRODUCT(32)
ADX_PRODUCT(48)
ADX_PRODUCT(64)
#endif

/* 1 where the CPU runs mulx and adcx / adox (BMI2 and ADX: cpuid leaf 7, EBX bits 8 and 19), and the products
 * use them unless scalar_products(True) said otherwise */
static int adx_usable = 0, adx_active = 0;

static MulFn
mul_for(Py_ssize_t n)
{
#ifdef HAVE_ADX
    if (adx_active)
        switch (n) {
        case 4: return adx_mul_4;
        case 8: return adx_mul_8;
        case 16: return adx_mul_16;
        case 32: return adx_mul_32;
        case 48: return adx_mul_48;
        case 64: return adx_mul_64;
        }
#endif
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

/* ---- products by a constant from its table ----------------------------------------------------------------
 *
 * Why: most constants of the loop are the same in every step (the controller side's Enc(Φ), the plant side's g^-r
 * and h^-r of Φ's entries, scale's Enc(α)), and a product by a constant b can skip half of Montgomery's work when b
 * is expanded once into a table of T = ceil(n / FIXED_DIGIT) residues
 *     tab[k] = b R^-1 2^(64 (D k + D + 1)) mod p        (D = FIXED_DIGIT; R the kernel's)
 * Then, a's limbs taken D at a time, sum_k (a's digit k) tab[k] = a b R^-1 2^(64 (D + 1)) (mod p): n rows of one
 * limb of a times one residue of the table (the first half of a CIOS row each), then D + 1 reduction rows dividing
 * by 2^(64 (D + 1)), about n + D + 1 rows against CIOS's 2 n. The result is mont(a, b), the same residue, so a
 * table stands in for its constant wherever one is taken (mul, dec_sums, dec_plus_psi, scale_rows, given the
 * modulus as (ninv, kernel, T)). D trades the table's size (T n limbs: 2 KiB per constant at 2048 bits) for the
 * reduction rows: with one limb per digit (8 KiB) the loop's tables no longer fit this machine's caches.
 * Bounds: every digit is below 2^(64 D) and every entry below p < 2^(64 n), so the sum is below T 2^(64 (n + D)),
 * n + D + 1 limbs; each reduction row maps t to (t + m p) / 2^64 < t / 2^64 + p, so after D + 1 of them t < 2p
 * (T + 2 < 2^64), and one subtraction (branch-free) makes it canonical. */

/* t[from..top] += carry, carried through (branch-free) */
static inline __attribute__((always_inline)) void
carry_through(uint64_t *t, int from, int top, uint64_t carry)
{
    for (int j = from; j <= top; j++) {
        uint64_t s = t[j] + carry;
        carry = s < carry;
        t[j] = s;
    }
}

/* one reduction row's tail: t[j - 1] = t[j] + carry for j = from..hi, then t[hi] = the carry out */
static inline __attribute__((always_inline)) void
shift_down(uint64_t *t, int from, int hi, uint64_t carry)
{
    for (int j = from; j <= hi; j++) {
        uint64_t s = t[j] + carry;
        carry = s < carry;
        t[j - 1] = s;
    }
    t[hi] = carry;
}

/* r = mont(a, b) from b's table (above); n may be a constant at the call site. r may alias a. */
static inline __attribute__((always_inline)) void
fixed_mul_n(uint64_t *r, const uint64_t *a, const uint64_t *tab, const uint64_t *restrict p, uint64_t ninv,
            const int n)
{
    const int top = n + FIXED_DIGIT; /* t[0..top] */
    uint64_t t[MAX_LIMBS + FIXED_DIGIT + 1];
    for (int j = 0; j <= top; j++)
        t[j] = 0;
    for (int i = 0; i < n; i++) { /* t += a_i tab[i / D] 2^(64 (i mod D)) */
        const int l = i % FIXED_DIGIT;
        const uint64_t *b = tab + (size_t)(i / FIXED_DIGIT) * (size_t)n, ai = a[i];
        uint64_t carry = 0;
        for (int j = 0; j < n; j++) {
            u128 s = (u128)b[j] * ai + t[l + j] + carry;
            t[l + j] = (uint64_t)s;
            carry = (uint64_t)(s >> 64);
        }
        carry_through(t, l + n, top, carry);
    }
    for (int k = 0; k <= FIXED_DIGIT; k++) { /* t = (t + m p) / 2^64, t[0..hi] live */
        const int hi = top - k;
        uint64_t m = t[0] * ninv;
        u128 s = (u128)m * p[0] + t[0];
        uint64_t carry = (uint64_t)(s >> 64);
        for (int j = 1; j < n; j++) {
            s = (u128)m * p[j] + t[j] + carry;
            t[j - 1] = (uint64_t)s;
            carry = (uint64_t)(s >> 64);
        }
        shift_down(t, n, hi, carry);
    }
    subtract_unless_below(r, t, p, n);
}

SPECIALIZED(fixed_mul, 16)
SPECIALIZED(fixed_mul, 32)
SPECIALIZED(fixed_mul, 48)
SPECIALIZED(fixed_mul, 64)
ANY_WIDTH(fixed_mul)

#ifdef HAVE_ADX
/* The same with the rows of adx_mul_N: a table row's phase 1 at t + l, then the reduction rows' phase 2, their
 * carries taken on in C (bit for bit fixed_mul_n's). */
#define ADX_FIXED(N)                                                                                            \
    static void adx_fixed_##N(uint64_t *r, const uint64_t *a, const uint64_t *tab, const uint64_t *p,           \
                              uint64_t ninv, int n)                                                             \
    {                                                                                                           \
        (void)n;                                                                                                \
        const int top = N + FIXED_DIGIT;                                                                        \
        uint64_t t[N + FIXED_DIGIT + 1], carry;                                                                 \
        memset(t, 0, sizeof t);                                                                                 \
        for (int i = 0; i < N; i++) {                                                                           \
            const int l = i % FIXED_DIGIT;                                                                      \
            __asm__ volatile("xor %%r10d, %%r10d\n\t"                                                           \
                             "mov %[ai], %%rdx\n\t" ADX_ROW1_##N ADX_ROW1_END(N) "mov %%rax, %[c]\n\t"          \
                             : [c] "=r"(carry)                                                                  \
                             : [a] "r"(tab + (size_t)(i / FIXED_DIGIT) * N), [t] "r"(t + l), [ai] "r"(a[i])     \
                             : "rax", "rdx", "r9", "r10", "r11", "cc", "memory");                               \
            carry_through(t, l + N + 1, top, carry);                                                            \
        }                                                                                                       \
        for (int k = 0; k <= FIXED_DIGIT; k++) {                                                                \
            __asm__ volatile(ADX_ROW2(N) "mov $0, %%eax\n\t"                                                    \
                             "adcx %%r11, %%rax\n\t"                                                            \
                             "adox %%r11, %%rax\n\t"                                                            \
                             "mov %%rax, %[c]\n\t"                                                              \
                             : [c] "=r"(carry)                                                                  \
                             : [t] "r"(t), [p] "r"(p), [ninv] "r"(ninv)                                         \
                             : "rax", "rdx", "r9", "r10", "r11", "cc", "memory");                               \
            shift_down(t, N + 1, top - k, carry);                                                               \
        }                                                                                                       \
        subtract_unless_below(r, t, p, N);                                                                      \
    }
ADX_FIXED(16)
ADX_FIXED(32)
ADX_FIXED(48)
ADX_FIXED(64)
#endif

static FixedFn
fixed_for(Py_ssize_t n)
{
#ifdef HAVE_ADX
    if (adx_active)
        switch (n) {
        case 16: return adx_fixed_16;
        case 32: return adx_fixed_32;
        case 48: return adx_fixed_48;
        case 64: return adx_fixed_64;
        }
#endif
    switch (n) {
    case 16: return fixed_mul_16;
    case 32: return fixed_mul_32;
    case 48: return fixed_mul_48;
    case 64: return fixed_mul_64;
    default: return fixed_mul_any;
    }
}

/* ---- argument handling -------------------------------------------------------------------------------------- */

static int ifma_usable = 0; /* set by detect_cpu: the CPU and the OS run AVX-512 IFMA */

/* p as n limbs (a buffer of n uint64, odd, > 1), ninv and the kernel; 0 with an exception set otherwise */
INTERNAL int
modulus_from(Modulus *m, Py_buffer *p, unsigned long long ninv, int kernel)
{
    Py_ssize_t n = p->len / 8;
    const uint64_t *pp = p->buf;
    if (p->len % 8 != 0 || n < 1 || n > MAX_LIMBS || !(pp[0] & 1) || (n == 1 && pp[0] == 1) ||
        (uint64_t)(pp[0] * (uint64_t)ninv) != (uint64_t)-1 || kernel < 0 || kernel > 1 ||
        (kernel == 1 && !ifma_usable)) {
        PyErr_SetString(PyExc_ValueError, "the modulus must be odd, > 1, of at most 256 limbs, with ninv = -1/p, "
                                          "and the kernel one this machine runs");
        return 0;
    }
    m->n = n;
    m->ninv = (uint64_t)ninv;
    m->p = pp;
    m->mul = mul_for(n);
    m->kernel = kernel;
    m->L = (int)((64 * n + 51) / 52);
    m->extra = kernel == 1 ? 52 * m->L - 64 * (int)n : 0;
    m->rows = 0;
    m->fixed = fixed_for(n);
    return 1;
}

/* modulus_from for the functions that take constants: the modulus as (ninv, kernel) (constants as residues) or
 * (ninv, kernel, rows) (constants as tables of rows = ceil(n / FIXED_DIGIT) residues; 0: as residues) */
INTERNAL int
modulus_with_constants(Modulus *m, Py_buffer *p, PyObject *mod)
{
    unsigned long long ninv;
    int kernel;
    Py_ssize_t rows = 0;
    if (!PyTuple_Check(mod) || !PyArg_ParseTuple(mod, "Ki|n", &ninv, &kernel, &rows)) {
        if (!PyErr_Occurred() || PyErr_ExceptionMatches(PyExc_TypeError)) {
            PyErr_Clear();
            PyErr_SetString(PyExc_TypeError, "the modulus must be (ninv, kernel) or (ninv, kernel, table rows)");
        }
        return 0;
    }
    if (!modulus_from(m, p, ninv, kernel))
        return 0;
    if (rows != 0 && rows != (m->n + FIXED_DIGIT - 1) / FIXED_DIGIT) {
        PyErr_Format(PyExc_ValueError, "tables of constants mod a %zd-limb p have %zd rows, not %zd", m->n,
                     (m->n + FIXED_DIGIT - 1) / FIXED_DIGIT, rows);
        return 0;
    }
    m->rows = rows;
    return 1;
}

/* r = r 2^-e mod p for r < p and 0 < e < 64 (e = 0: nothing to do): one partial REDC row, so that a scalar
 * product has the IFMA kernel's R when that kernel runs (chains of single products stay scalar) */
static void
divide_by_power_of_two(uint64_t *r, const Modulus *m)
{
    int e = m->extra;
    if (e <= 0) /* 52 L = 64 n: the kernels' R agree */
        return;
    Py_ssize_t n = m->n;
    uint64_t q = (r[0] * m->ninv) & (((uint64_t)1 << e) - 1), carry = 0, t[MAX_LIMBS + 1];
    for (Py_ssize_t j = 0; j < n; j++) {
        u128 s = (u128)q * m->p[j] + r[j] + carry;
        t[j] = (uint64_t)s;
        carry = (uint64_t)(s >> 64);
    }
    t[n] = carry; /* t = r + q p < 2^e p + p, divisible by 2^e */
    for (Py_ssize_t j = 0; j < n; j++)
        t[j] = (t[j] >> e) | (t[j + 1] << (64 - e));
    t[n] >>= e;
    uint64_t d[MAX_LIMBS], borrow = 0;
    for (Py_ssize_t j = 0; j < n; j++) {
        u128 s = (u128)t[j] - m->p[j] - borrow;
        d[j] = (uint64_t)s;
        borrow = (uint64_t)(s >> 64) & 1;
    }
    uint64_t keep_t = (uint64_t)0 - (uint64_t)((t[n] == 0) & (borrow == 1));
    for (Py_ssize_t j = 0; j < n; j++)
        r[j] = (t[j] & keep_t) | (d[j] & ~keep_t);
}

/* one product in the kernel's R */
INTERNAL void
mont_one(const Modulus *m, uint64_t *r, const uint64_t *a, const uint64_t *b)
{
    m->mul(r, a, b, m->p, m->ninv, (int)m->n);
    if (m->extra)
        divide_by_power_of_two(r, m);
}

#if defined(__x86_64__) && defined(__GNUC__) && (__GNUC__ >= 8 || defined(__clang__))
#include <immintrin.h>
#define HAVE_IFMA 1
#define MAX52 ((64 * MAX_LIMBS + 51) / 52)
#define MASK52 ((uint64_t)0xFFFFFFFFFFFFF)

/* limbs 52-bit of x (n 64-bit limbs) into lane ``lane`` of a transposed (L x 8) array */
static inline void
to52(uint64_t *t, int lane, const uint64_t *x, Py_ssize_t n, int L)
{
    for (int k = 0; k < L; k++) {
        int bit = 52 * k, w = bit / 64, off = bit % 64;
        uint64_t v = w < n ? x[w] >> off : 0;
        if (off > 12 && w + 1 < n)
            v |= x[w + 1] << (64 - off);
        t[8 * k + lane] = v & MASK52;
    }
}

static inline void
from52(uint64_t *x, const uint64_t *t, int lane, Py_ssize_t n, int L)
{
    memset(x, 0, 8 * (size_t)n);
    for (int k = 0; k < L; k++) {
        int bit = 52 * k, w = bit / 64, off = bit % 64;
        uint64_t v = t[8 * k + lane];
        if (w < n)
            x[w] |= v << off;
        if (off > 12 && w + 1 < n)
            x[w + 1] |= v >> (64 - off);
    }
}

/* Eight Montgomery products at once, one per 64-bit lane of AVX-512 registers, in radix 2^52 with IFMA's
 * 52-bit multiply-accumulate (vpmadd52luq / vpmadd52huq): out[k] = a[k] b[k] 2^(-52 L) mod p, for a[k] < 2^(64 n)
 * and b[k] < p. Operand scanning into a 2L + 1 limb accumulator: every limb collects at most 4 L 52-bit terms
 * plus the small carries (4 L 2^52 + 2^12 < 2^63 for L <= 512; MAX_LIMBS gives L <= 316), so carries wait until
 * the end. out may alias a or b. */
__attribute__((target("avx512f,avx512ifma"))) static void
mont8(const Modulus *m, uint64_t *const *out, const uint64_t *const *a, const uint64_t *const *b)
{
    int L = m->L;
    Py_ssize_t n = m->n;
    uint64_t ta[8 * MAX52] __attribute__((aligned(64))), tb[8 * MAX52] __attribute__((aligned(64)));
    uint64_t tp[MAX52];
    __m512i T[2 * MAX52 + 1];
    for (int lane = 0; lane < 8; lane++) {
        to52(ta, lane, a[lane], n, L);
        to52(tb, lane, b[lane], n, L);
    }
    for (int k = 0; k < L; k++) { /* p in radix 2^52 */
        int bit = 52 * k, w = bit / 64, off = bit % 64;
        uint64_t v = w < n ? m->p[w] >> off : 0;
        if (off > 12 && w + 1 < n)
            v |= m->p[w + 1] << (64 - off);
        tp[k] = v & MASK52;
    }
    const __m512i zero = _mm512_setzero_si512(), mask = _mm512_set1_epi64((long long)MASK52);
    const __m512i ninv = _mm512_set1_epi64((long long)(m->ninv & MASK52));
    for (int k = 0; k < 2 * L + 1; k++)
        T[k] = zero;
    for (int i = 0; i < L; i++) {
        __m512i bi = _mm512_load_si512((const void *)(tb + 8 * i));
        for (int j = 0; j < L; j++) {
            __m512i aj = _mm512_load_si512((const void *)(ta + 8 * j));
            T[i + j] = _mm512_madd52lo_epu64(T[i + j], aj, bi);
            T[i + j + 1] = _mm512_madd52hi_epu64(T[i + j + 1], aj, bi);
        }
        __m512i q = _mm512_madd52lo_epu64(zero, T[i], ninv); /* T[i] + q p_0 = 0 mod 2^52 */
        for (int j = 0; j < L; j++) {
            __m512i pj = _mm512_set1_epi64((long long)tp[j]);
            T[i + j] = _mm512_madd52lo_epu64(T[i + j], pj, q);
            T[i + j + 1] = _mm512_madd52hi_epu64(T[i + j + 1], pj, q);
        }
        T[i + 1] = _mm512_add_epi64(T[i + 1], _mm512_srli_epi64(T[i], 52));
    }
    /* the result is T[L .. 2L], < 2p: normalize to 52-bit limbs, then subtract p unless that borrows */
    for (int k = L; k < 2 * L; k++) {
        T[k + 1] = _mm512_add_epi64(T[k + 1], _mm512_srli_epi64(T[k], 52));
        T[k] = _mm512_and_si512(T[k], mask);
    }
    __m512i borrow = zero;
    for (int k = 0; k < L; k++) {
        __m512i d = _mm512_sub_epi64(_mm512_sub_epi64(T[L + k], _mm512_set1_epi64((long long)tp[k])), borrow);
        borrow = _mm512_srli_epi64(d, 63);
        _mm512_store_si512((void *)(ta + 8 * k), _mm512_and_si512(d, mask));
    }
    __m512i top = _mm512_sub_epi64(T[2 * L], borrow);
    __mmask8 negative = _mm512_test_epi64_mask(top, _mm512_set1_epi64(INT64_MIN)); /* keep T there */
    for (int k = 0; k < L; k++)
        _mm512_store_si512((void *)(ta + 8 * k),
                           _mm512_mask_blend_epi64(negative, _mm512_load_si512((const void *)(ta + 8 * k)), T[L + k]));
    for (int lane = 0; lane < 8; lane++)
        from52(out[lane], ta, lane, n, L);
}
#endif

/* k <= 8 products out[i] = mont(a[i], b[i]) in the kernel's R: eight lanes at once where the IFMA kernel runs */
INTERNAL void
mont_batch(const Modulus *m, uint64_t *const *out, const uint64_t *const *a, const uint64_t *const *b, int k)
{
#ifdef HAVE_IFMA
    if (m->kernel == 1) {
        if (k == 8) {
            mont8(m, out, a, b);
            return;
        }
        uint64_t spare[MAX_LIMBS]; /* the padding lanes' results, written one after another and dropped */
        uint64_t *o[8];
        const uint64_t *x[8], *y[8];
        for (int i = 0; i < 8; i++) {
            o[i] = i < k ? out[i] : spare;
            x[i] = i < k ? a[i] : a[0];
            y[i] = i < k ? b[i] : b[0];
        }
        mont8(m, o, x, y);
        return;
    }
#endif
    for (int i = 0; i < k; i++)
        mont_one(m, out[i], a[i], b[i]);
}

/* k <= 8 products out[i] = mont(a[i], b[i]) where every b[i] is a constant in the modulus's form (constant_at) */
INTERNAL void
constant_batch(const Modulus *m, uint64_t *const *out, const uint64_t *const *a, const uint64_t *const *b, int k)
{
    if (!m->rows) {
        mont_batch(m, out, a, b, k);
        return;
    }
    for (int i = 0; i < k; i++)
        m->fixed(out[i], a[i], b[i], m->p, m->ninv, (int)m->n);
}

/* a buffer of whole constants (constant_at): their count, or -1 with an exception set */
INTERNAL Py_ssize_t
constants(const Py_buffer *b, const Modulus *m, const char *what)
{
    Py_ssize_t size = 8 * m->n * (m->rows ? m->rows : 1);
    if (b->len % size != 0) {
        PyErr_Format(PyExc_ValueError, "%s is not a whole number of %s", what, m->rows ? "tables" : "residues");
        return -1;
    }
    return b->len / size;
}

/* a buffer of whole residues of m->n limbs: their count, or -1 with an exception set */
INTERNAL Py_ssize_t
residues(const Py_buffer *b, const Modulus *m, const char *what)
{
    Py_ssize_t row = 8 * m->n;
    if (b->len % row != 0) {
        PyErr_Format(PyExc_ValueError, "%s is not a whole number of %zd-limb residues", what, m->n);
        return -1;
    }
    return b->len / row;
}

/* whether every one of count indices is in [0, bound); an exception set if not */
INTERNAL int
indices_within(const int64_t *ix, Py_ssize_t count, Py_ssize_t bound, const char *what)
{
    for (Py_ssize_t k = 0; k < count; k++)
        if (ix[k] < 0 || ix[k] >= bound) {
            PyErr_Format(PyExc_IndexError, "%s[%zd] = %lld is outside 0..%zd", what, k, (long long)ix[k], bound - 1);
            return 0;
        }
    return 1;
}

/* an index buffer (int64): its length, or -1 with an exception set if an index is outside [0, bound) */
INTERNAL Py_ssize_t
indices(const Py_buffer *b, Py_ssize_t bound, const char *what)
{
    if (b->len % 8 != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be int64", what);
        return -1;
    }
    Py_ssize_t count = b->len / 8;
    return indices_within(b->buf, count, bound, what) ? count : -1;
}

/* ---- mul: the ⊗ of whole arrays --------------------------------------------------------------------------- */

/* mul(out, a, b, p, mod, ia, ib, a1=None): out[k] = mont(a[ia[k]], b[ib[k]]) for every k; ia / ib may be None
 * (then k itself). b's residues must be below p (they are the constants: Enc(Φ) in Montgomery form, R^2, a factor);
 * with mod = (ninv, kernel, rows), b holds their tables (constant_at).
 * With a1, ia indexes a's residues followed by a1's, without joining them: the controller side's ⊗ gathers ξ's
 * entries straight from an arm's own ciphertexts and the other arm's (JoinedProducts.try_times, steps.py). */
INTERNAL PyObject *
mul(PyObject *self, PyObject *args)
{
    Py_buffer out, a, b, p, ia = {0}, ib = {0}, a1 = {0};
    PyObject *mod, *ia_obj, *ib_obj, *a1_obj = Py_None, *result = NULL;
    int64_t *index_copy = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "w*y*y*y*OOO|O", &out, &a, &b, &p, &mod, &ia_obj, &ib_obj, &a1_obj))
        return NULL;
    if ((ia_obj != Py_None && PyObject_GetBuffer(ia_obj, &ia, PyBUF_SIMPLE) < 0) ||
        (ib_obj != Py_None && PyObject_GetBuffer(ib_obj, &ib, PyBUF_SIMPLE) < 0) ||
        (a1_obj != Py_None && PyObject_GetBuffer(a1_obj, &a1, PyBUF_SIMPLE) < 0))
        goto done;
    if (!modulus_with_constants(&m, &p, mod))
        goto done;
    Py_ssize_t count = residues(&out, &m, "out"), na = residues(&a, &m, "a"), nb = constants(&b, &m, "b");
    Py_ssize_t n1 = a1.obj ? residues(&a1, &m, "a1") : 0;
    if (count < 0 || na < 0 || nb < 0 || n1 < 0)
        goto done;
    if (a1.obj && !ia.buf) {
        PyErr_SetString(PyExc_ValueError, "mul: a1 needs the indices ia");
        goto done;
    }
    Py_ssize_t ka = ia.buf ? ia.len / 8 : na, kb = ib.buf ? ib.len / 8 : nb;
    if ((ia.buf && ia.len % 8) || (ib.buf && ib.len % 8) || ka != count || kb != count) {
        PyErr_SetString(PyExc_ValueError, "mul: the operands (or their int64 indices) and the output differ in length");
        goto done;
    }
    /* the indices are copied, then checked: the loop runs without the GIL, and another thread could otherwise
     * change an index after its check */
    index_copy = PyMem_Malloc(8 * (size_t)(2 * count + 1));
    if (index_copy == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    if (ia.buf)
        memcpy(index_copy, ia.buf, (size_t)ia.len);
    if (ib.buf)
        memcpy(index_copy + count, ib.buf, (size_t)ib.len);
    if ((ia.buf && !indices_within(index_copy, count, na + n1, "ia")) ||
        (ib.buf && !indices_within(index_copy + count, count, nb, "ib")))
        goto done;
    {
        uint64_t *o = out.buf;
        const uint64_t *x = a.buf, *x1 = a1.obj ? a1.buf : NULL, *y = b.buf;
        const int64_t *ja = ia.buf ? index_copy : NULL, *jb = ib.buf ? index_copy + count : NULL;
        Py_ssize_t n = m.n;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < count; k += 8) {
            int c = count - k < 8 ? (int)(count - k) : 8;
            uint64_t *op[8];
            const uint64_t *xp[8], *yp[8];
            for (int i = 0; i < c; i++) {
                Py_ssize_t j = ja ? ja[k + i] : k + i;
                op[i] = o + (k + i) * n;
                xp[i] = j < na ? x + j * n : x1 + (j - na) * n;
                yp[i] = constant_at(&m, y, jb ? jb[k + i] : k + i);
            }
            constant_batch(&m, op, xp, yp, c);
        }
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyMem_Free(index_copy);
    PyBuffer_Release(&out);
    PyBuffer_Release(&a);
    PyBuffer_Release(&b);
    PyBuffer_Release(&p);
    if (ia.buf)
        PyBuffer_Release(&ia);
    if (ib.buf)
        PyBuffer_Release(&ib);
    if (a1.obj)
        PyBuffer_Release(&a1);
    return result;
}


/* ---- what the module says about the kernels ---------------------------------------------------------------- */

/* which kernels this CPU runs (AVX-512 IFMA; BMI2 and ADX), once at import */
INTERNAL void
detect_cpu(void)
{
#ifdef HAVE_IFMA
    __builtin_cpu_init();
    ifma_usable = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512ifma");
#endif
#ifdef HAVE_ADX
    unsigned int eax, ebx, ecx, edx;
    /* __get_cpuid_max and the __cpuid_count macro are in every cpuid.h since GCC 4.3 (__get_cpuid_count only
     * since 6.3) */
    if (__get_cpuid_max(0, 0) >= 7) {
        __cpuid_count(7, 0, eax, ebx, ecx, edx);
        adx_usable = adx_active = ((ebx >> 8) & 1) && ((ebx >> 19) & 1);
    }
#endif
}

INTERNAL PyObject *
kernels(PyObject *self, PyObject *unused)
{
    return ifma_usable ? Py_BuildValue("(ii)", 0, 1) : Py_BuildValue("(i)", 0);
}

/* scalar_products(portable=None) -> str: which code runs the scalar products ("adx": mulx with two carry chains,
 * for 4 to 64 limbs in steps of the specialized widths; "portable": C); portable=True / False chooses (ADX only
 * where the CPU has it) */
INTERNAL PyObject *
scalar_products(PyObject *self, PyObject *args)
{
    PyObject *portable = Py_None;
    if (!PyArg_ParseTuple(args, "|O", &portable))
        return NULL;
    if (portable != Py_None) {
        int flag = PyObject_IsTrue(portable);
        if (flag < 0)
            return NULL;
        adx_active = adx_usable && !flag;
    }
    return PyUnicode_FromString(adx_active ? "adx" : "portable");
}

