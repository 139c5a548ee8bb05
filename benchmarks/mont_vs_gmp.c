/* One 2048-bit Montgomery product: encmc's own kernels (encmc_cli/crypto/fast/kernels.c, included whole: the
 * portable C CIOS and, where the CPU has BMI2 and ADX, the mulx/adcx/adox code) against GMP's mpn_mul_n followed
 * by a Montgomery reduction with mpn_addmul_1 (what encmc's earlier C extension ran), and mpn_mul_n alone.
 * Each figure is the minimum over many short timings of independent products, so that a busy moment of a shared
 * machine does not count. Needs GMP's header and Python's (the kernels' source includes Python.h; nothing of
 * Python is linked: the linker drops the unused module functions).
 *
 *     cc -O3 -funroll-loops -I"$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["include"])')" \
 *        -ffunction-sections -fdata-sections -Wl,--gc-sections -o mont_vs_gmp benchmarks/mont_vs_gmp.c -lgmp
 *
 * benchmarks/bench.py builds and runs it where gmp.h is present (block "mont_vs_gmp" of results.json).
 */
#include "../encmc_cli/crypto/fast/kernels.c"
#include <gmp.h>
#include <stdio.h>
#include <time.h>

#define N 32
#define BATCH 16
#define TRIALS 3000

static double now(void) { struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts); return ts.tv_sec + ts.tv_nsec * 1e-9; }

/* the least time of TRIALS runs of BATCH products, per product, in µs */
#define BEST(body)                                                                                              \
    ({                                                                                                          \
        double best_ = 1e9;                                                                                     \
        for (int trial_ = 0; trial_ < TRIALS; trial_++) {                                                        \
            double t0_ = now();                                                                                 \
            for (int k = 0; k < BATCH; k++) { body; }                                                           \
            double d_ = now() - t0_;                                                                            \
            if (d_ < best_) best_ = d_;                                                                         \
        }                                                                                                       \
        best_ / BATCH * 1e6;                                                                                    \
    })

int main(void)
{
    mpz_t p, x, R, chk, got;
    mpz_inits(p, x, R, chk, got, NULL);
    gmp_randstate_t st;
    gmp_randinit_default(st);
    mpz_urandomb(p, st, 64 * N);
    mpz_setbit(p, 64 * N - 1);
    mpz_setbit(p, 0);
    static uint64_t P[N], A[BATCH][N], B[BATCH][N], Out[BATCH][N];
    mpz_export(P, NULL, -1, 8, 0, 0, p);
    for (int k = 0; k < BATCH; k++) {
        mpz_urandomm(x, st, p);
        mpz_export(A[k], NULL, -1, 8, 0, 0, x);
        mpz_urandomm(x, st, p);
        mpz_export(B[k], NULL, -1, 8, 0, 0, x);
    }
    uint64_t inv = P[0];
    for (int i = 0; i < 6; i++)
        inv *= 2 - P[0] * inv;
    uint64_t ninv = -inv;
    mpz_set_ui(R, 1);
    mpz_mul_2exp(R, R, 64 * N);
    mpz_invert(R, R, p);
    unsigned int eax, ebx, ecx, edx;
    adx_usable = __get_cpuid_count(7, 0, &eax, &ebx, &ecx, &edx) && ((ebx >> 8) & 1) && ((ebx >> 19) & 1);
    for (int code = 0; code <= adx_usable; code++) {
        adx_active = code;
        MulFn mul = mul_for(N);
        mul(Out[0], A[0], B[0], P, ninv, N); /* check: a b R^-1 mod p */
        mpz_import(got, N, -1, 8, 0, 0, Out[0]);
        mpz_import(chk, N, -1, 8, 0, 0, A[0]);
        mpz_import(x, N, -1, 8, 0, 0, B[0]);
        mpz_mul(chk, chk, x);
        mpz_mul(chk, chk, R);
        mpz_mod(chk, chk, p);
        if (mpz_cmp(chk, got) != 0) {
            printf("wrong product from the %s code\n", code ? "adx" : "portable");
            return 1;
        }
        double us = BEST(mul(Out[k], A[k], B[k], P, ninv, N));
        printf("encmc %s: %.3f us\n", code ? "adx" : "portable", us);
    }
    static mp_limb_t T[BATCH][2 * N + 1];
    double us = BEST({
        mp_limb_t *t = T[k];
        mpn_mul_n(t, A[k], B[k], N);
        t[2 * N] = 0;
        for (int i = 0; i < N; i++) { /* REDC one limb at a time; the carries ripple into the top half */
            mp_limb_t c = mpn_addmul_1(t + i, P, N, t[i] * ninv);
            mpn_add_1(t + i + N, t + i + N, N + 1 - i, c);
        }
        if (t[2 * N] || mpn_cmp(t + N, P, N) >= 0)
            mpn_sub_n(t + N, t + N, P, N);
    });
    printf("GMP mpn mul+redc: %.3f us\n", us);
    us = BEST(mpn_mul_n(T[k], A[k], B[k], N));
    printf("GMP mpn_mul_n only: %.3f us\n", us);
    return 0;
}
