/* One 2048-bit Montgomery product: encmc's scalar CIOS on unsigned __int128 (the kernel of
 * encmc_cli/crypto/fast/_montgomery.c, limb count fixed at compile time) against GMP's mpn_mul_n followed by a
 * Montgomery reduction with mpn_addmul_1 (what encmc's earlier C extension ran), and mpn_mul_n alone.
 * The measurement behind the choice of a GMP-free C part (benchmarks/README.md); needs GMP's header.
 *
 *     cc -O3 -funroll-loops -o mont_vs_gmp benchmarks/mont_vs_gmp.c -lgmp && ./mont_vs_gmp
 *
 * benchmarks/bench.py builds and runs it where gmp.h is present (block "mont_vs_gmp" of results.json).
 */
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <time.h>
#include <gmp.h>
typedef unsigned __int128 u128;
#define N 32
/* CIOS Montgomery: r = a b R^-1 mod p, inputs < p, p odd, n limbs */
static void mont_mul(uint64_t *r, const uint64_t *a, const uint64_t *b, const uint64_t *p, uint64_t pinv) { const int n = N;
    uint64_t t[N + 2];
    memset(t, 0, sizeof(uint64_t) * (n + 2));
    for (int i = 0; i < n; i++) {
        u128 c = 0;
        uint64_t ai = a[i];
        for (int j = 0; j < n; j++) {
            c = (u128)ai * b[j] + t[j] + (uint64_t)(c >> 64) ;
            t[j] = (uint64_t)c;
        }
        u128 s = (u128)t[n] + (uint64_t)(c >> 64);
        t[n] = (uint64_t)s; t[n + 1] = (uint64_t)(s >> 64);
        uint64_t m = t[0] * pinv;
        c = (u128)m * p[0] + t[0];
        for (int j = 1; j < n; j++) {
            c = (u128)m * p[j] + t[j] + (uint64_t)(c >> 64);
            t[j - 1] = (uint64_t)c;
        }
        s = (u128)t[n] + (uint64_t)(c >> 64);
        t[n - 1] = (uint64_t)s;
        t[n] = t[n + 1] + (uint64_t)(s >> 64);
    }
    /* conditional subtract */
    uint64_t d[N]; u128 br = 0;
    for (int j = 0; j < n; j++) { u128 x = (u128)t[j] - p[j] - (uint64_t)br; d[j] = (uint64_t)x; br = (x >> 64) & 1; }
    int ge = t[n] || !br;
    memcpy(r, ge ? d : t, sizeof(uint64_t) * n);
}
static uint64_t neginv(uint64_t p0) { uint64_t x = 1; for (int i = 0; i < 7; i++) x *= 2 - p0 * x; return -x; }
static double now(void) { struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts); return ts.tv_sec + ts.tv_nsec * 1e-9; }
int main(void) {
    mpz_t p, a, b, R, r, chk; mpz_inits(p, a, b, R, r, chk, NULL);
    gmp_randstate_t st; gmp_randinit_default(st);
    mpz_urandomb(p, st, 2048); mpz_setbit(p, 2047); mpz_setbit(p, 0);
    mpz_urandomm(a, st, p); mpz_urandomm(b, st, p);
    uint64_t P[N], A[N], B[N], Rr[N];
    memset(P,0,sizeof P); memset(A,0,sizeof A); memset(B,0,sizeof B);
    mpz_export(P, NULL, -1, 8, 0, 0, p); mpz_export(A, NULL, -1, 8, 0, 0, a); mpz_export(B, NULL, -1, 8, 0, 0, b);
    uint64_t pinv = neginv(P[0]);
    mont_mul(Rr, A, B, P, pinv);
    mpz_import(r, N, -1, 8, 0, 0, Rr);
    /* check: r == a b R^-1 */
    mpz_set_ui(R, 1); mpz_mul_2exp(R, R, 64 * N); mpz_invert(R, R, p);
    mpz_mul(chk, a, b); mpz_mul(chk, chk, R); mpz_mod(chk, chk, p);
    printf("correct: %d\n", mpz_cmp(chk, r) == 0);
    int iters = 1000000;
    double t0 = now();
    for (int i = 0; i < iters; i++) { mont_mul(A, A, B, P, pinv); }
    double t1 = now();
    printf("int128 CIOS: %.3f us\n", (t1 - t0) / iters * 1e6);
    /* GMP mpn: mul_n + redc via addmul_1 */
    mp_limb_t T[2 * N + 1], Pm[N], Am[N], Bm[N];
    memcpy(Pm, P, sizeof P); memcpy(Am, A, sizeof A); memcpy(Bm, B, sizeof B);
    t0 = now();
    for (int i = 0; i < iters; i++) {
        mpn_mul_n(T, Am, Bm, N); T[2 * N] = 0;
        mp_limb_t carry = 0;
        for (int k = 0; k < N; k++) {
            mp_limb_t m = T[k] * pinv;
            mp_limb_t c = mpn_addmul_1(T + k, Pm, N, m);
            carry = mpn_add_1(T + k + N, T + k + N, N - k + 1 - 1 + 1 > 0 ? N - k : 1, c) ;
        }
        if (mpn_cmp(T + N, Pm, N) >= 0) mpn_sub_n(T + N, T + N, Pm, N);
        memcpy(Am, T + N, sizeof Am);
    }
    t1 = now();
    printf("GMP mpn mul+redc: %.3f us\n", (t1 - t0) / iters * 1e6);
    t0 = now();
    for (int i = 0; i < iters; i++) { mpn_mul_n(T, Am, Bm, N); }
    t1 = now();
    printf("GMP mpn_mul_n only: %.3f us\n", (t1 - t0) / iters * 1e6);
    return 0;
}
