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
 * is as fast as GMP's mpn_mul_n followed by an mpn_addmul_1 reduction at 32 limbs when compiled for the CPU
 * (hence the x86-64-v3 clones below; portable code is about 1.4x slower: benchmarks/mont_vs_gmp.c). The limb
 * count is a compile-time constant for the common key sizes so the compiler unrolls the inner loops; other
 * sizes take the same code with a run-time count. Where the CPU has BMI2 and ADX (Intel since Broadwell, AMD
 * since Zen), the same CIOS rows run in inline assembly with two carry chains (adx_mul_N below), faster than the
 * compiler's single chain. Where the CPU has AVX-512 IFMA, eight independent products run at once in radix 2^52
 * (mont8 below). benchmarks/bench.py's "products" block measures each of them.
 *
 * mont(a, b) = a b R^-1 mod p with R = 2^(64 n) (the IFMA kernel: 2^(52 L)), for a < 2^(64 n) and b < p; the
 * result is always < p (canonical), so
 * results compare with memcmp. The final subtraction is branch-free. The table look-ups of the fixed-base powers
 * are not: they index by digits of the secret randomness, which a process sharing this machine's cache could
 * time (the plant side is trusted hardware in this system's model; see limbs.py).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef unsigned __int128 u128;

#define MAX_LIMBS 256 /* up to 16384-bit moduli */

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

typedef void (*MulFn)(uint64_t *, const uint64_t *, const uint64_t *, const uint64_t *, uint64_t, int);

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
#define FIXED_DIGIT 4

typedef MulFn FixedFn; /* the same arguments, b being the constant's table */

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

static int ifma_usable = 0; /* set at import: the CPU and the OS run AVX-512 IFMA */

/* p as n limbs (a buffer of n uint64, odd, > 1), ninv and the kernel; 0 with an exception set otherwise */
static int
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
static int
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

/* the constant k of a buffer of constants: a residue, or its table */
static inline const uint64_t *
constant_at(const Modulus *m, const uint64_t *base, Py_ssize_t k)
{
    return base + k * m->n * (m->rows ? m->rows : 1);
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
static void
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
static void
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
static void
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
static Py_ssize_t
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

/* whether every one of count indices is in [0, bound); an exception set if not */
static int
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
static Py_ssize_t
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
 * entries straight from an arm's own ciphertexts and the other arm's (Multiplier.times_joined). */
static PyObject *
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
static PyObject *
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
static PyObject *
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
static PyObject *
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
static PyObject *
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

/* dec_sums' work on a valid plan (plan_valid): the number of entries that failed the check, or -1 (no memory,
 * an exception set) */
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
            const uint64_t *y = dec + e * n; /* Dec, in [0, p) */
            uint64_t x[MAX_LIMBS];
            uint64_t *acc = sp, carry = 0;
            const uint64_t *add = y;
            if (compare(y, qq, n) > 0) { /* Dec - p < 0: add the magnitude p - Dec to the negative side */
                uint64_t borrow = 0;
                for (Py_ssize_t t = 0; t < n; t++) {
                    u128 s = (u128)m->p[t] - y[t] - borrow;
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
    PyMem_Free(dec);
    return failed;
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
static PyObject *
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
static PyObject *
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
static int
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

/* dec_plus_psi(products, gains, bits, plan_gains, g_mont, h_mont, cols, first, hints, order, ends, group_gains,
 *              group_rows, p, q, mod, log2_q, n_cols, bounds, psi) -> bool
 *
 * True with psi = ψ where the products are the usual step's: E ciphertexts ((E, 2, n) uint64, every component in
 * 1..p-1) whose gains (float64) are plan_gains exactly (the gains the plan of order, ends, group_gains and
 * group_rows was made for) and whose magnitude bounds ``bits`` have a maximum in [0, log2_q), with positive
 * finite gains; every used column's c1 (entry first[k]'s c1 times g^-r of that entry) found in ``hints`` (a dict
 * of c1 limbs as bytes -> c1^-s limbs as bytes), every entry's c1 the one its column implies (dec_sums), every
 * group's sum within 63 bits and within 2^ceil(max bits) n_cols, and every |ψ_r| <= bounds[r]. False otherwise,
 * with psi unspecified. An exception only where the plant side's own arrays disagree (a bug, not an input). */
static PyObject *
dec_plus_psi(PyObject *self, PyObject *args)
{
    Py_buffer prod = {0}, gains = {0}, bits = {0}, bounds = {0}, pgain, gm, hm, cols, first, order, ends, ggain, grow,
              p, q, out;
    PyObject *prod_obj, *gains_obj, *bits_obj, *bounds_obj, *hints, *mod, *result = NULL;
    int usual = 0;
    double log2_q;
    Py_ssize_t n_cols;
    uint64_t *work = NULL;
    Modulus m;
    if (!PyArg_ParseTuple(args, "OOOy*y*y*y*y*O!y*y*y*y*y*y*OdnOw*", &prod_obj, &gains_obj, &bits_obj, &pgain,
                          &gm, &hm, &cols, &first, &PyDict_Type, &hints, &order, &ends, &ggain, &grow, &p, &q, &mod,
                          &log2_q, &n_cols, &bounds_obj, &out))
        return NULL;
    if (!modulus_with_constants(&m, &p, mod))
        goto done;
    Py_ssize_t n = m.n, entries = constants(&gm, &m, "g_mont"), used = first.len / 8, groups = ends.len / 8,
               rows_out = out.len / 8;
    if (entries < 0)
        goto done;
    if (hm.len != gm.len || cols.len != 8 * entries || order.len != 8 * entries || first.len % 8 || ends.len % 8 ||
        pgain.len != 8 * entries || ggain.len != 8 * groups || grow.len != ggain.len || q.len != p.len ||
        out.len % 8 || groups == 0 || entries == 0 || n_cols < 0) {
        PyErr_SetString(PyExc_ValueError, "dec_plus_psi: the plant side's arrays do not agree in size");
        goto done;
    }
    if (!plan_valid(cols.buf, used, order.buf, ends.buf, entries, groups) ||
        !indices_within(first.buf, used, entries, "first") || !indices_within(grow.buf, groups, rows_out, "rows"))
        goto done;
    /* the bounds on ψ (the plant side's, but a public attribute: of another kind, the reference judges), then
     * what came from the controller side: its shape, kinds, components, gains and bounds */
    if (!native_buffer(bounds_obj, &bounds, "d") || bounds.len != out.len ||
        !native_buffer(prod_obj, &prod, "LQ") || prod.len != 16 * n * entries ||
        !native_buffer(gains_obj, &gains, "d") || gains.len != pgain.len ||
        !native_buffer(bits_obj, &bits, "d") || bits.len != pgain.len ||
        memcmp(gains.buf, pgain.buf, (size_t)pgain.len) != 0)
        goto decided;
    {
        const uint64_t *c = prod.buf;
        for (Py_ssize_t k = 0; k < 2 * entries; k++) { /* every component in 1..p-1 */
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
        work = PyMem_Malloc(8 * (2 * (size_t)used * (size_t)n + 2 * (size_t)groups * w) + (size_t)entries + 8);
        if (work == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        uint64_t *implied = work, *ys = implied + used * n, *plus = ys + used * n, *minus = plus + groups * w;
        unsigned char *bad = (unsigned char *)(minus + groups * w);
        const int64_t *fe = first.buf;
        for (Py_ssize_t k0 = 0; k0 < used; k0 += 8) { /* each used column's c1, as its first entry implies it */
            int cnt = used - k0 < 8 ? (int)(used - k0) : 8;
            uint64_t *op[8];
            const uint64_t *xp[8], *yp[8];
            for (int i = 0; i < cnt; i++) {
                op[i] = implied + (k0 + i) * n;
                xp[i] = c + 2 * fe[k0 + i] * n;
                yp[i] = constant_at(&m, gm.buf, fe[k0 + i]);
            }
            constant_batch(&m, op, xp, yp, cnt);
        }
        for (Py_ssize_t k = 0; k < used; k++) { /* and its hint c1^-s */
            PyObject *key = PyBytes_FromStringAndSize((const char *)(implied + k * n), 8 * n);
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
        }
        Py_ssize_t failed = dec_sums_core(&m, c, gm.buf, hm.buf, cols.buf, implied, ys, order.buf, ends.buf, entries,
                                          groups, q.buf, plus, minus, bad);
        if (failed < 0)
            goto done;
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
    PyBuffer_Release(&gm);
    PyBuffer_Release(&hm);
    PyBuffer_Release(&cols);
    PyBuffer_Release(&first);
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
static PyObject *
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
static PyObject *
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

static PyObject *
kernels(PyObject *self, PyObject *unused)
{
    return ifma_usable ? Py_BuildValue("(ii)", 0, 1) : Py_BuildValue("(i)", 0);
}

/* scalar_products(portable=None) -> str: which code runs the scalar products ("adx": mulx with two carry chains,
 * for 4 to 64 limbs in steps of the specialized widths; "portable": C); portable=True / False chooses (ADX only
 * where the CPU has it) */
static PyObject *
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
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && PyModule_AddIntConstant(mod, "FIXED_DIGIT", FIXED_DIGIT) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
