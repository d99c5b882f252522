/* half_convert.c: what 16-bit weight storage costs on this machine, apart from any kernel.
 * Each variant runs 15,100 8-float FMAs (the paper-sized actor's weight vectors) into 12 independent
 * chains; median and minimum of 1001 interleaved runs, in microseconds.
 *   f32_L2      float32 weights streamed from L2 (483 KB): the kernel's `floor`
 *   f32_L1      the same FMAs on 9.6 KB of float32 weights read again and again (L1): the FMA-only floor
 *   f16c_ymm    binary16 weights (242 KB), _mm256_cvtph_ps per 8 weights (what --weights f16 compiles to)
 *   f16c_xmm    binary16 weights, _mm_cvtph_ps per 4 weights, 128-bit FMAs
 *   int_3op     binary16 widened with integer ops (vpmovsxwd, vpslld 13, vpand; value scaled by 2^-112)
 *   bf16_1op    NOT binary16: bfloat16 pairs, one vpand or vpslld per 8 weights (a lower bound for any
 *               16-bit format that needs one integer op per vector)
 * Build and run: cc -std=c99 -O3 -funroll-loops -march=native -o hc half_convert.c && ./hc
 * (The weight values are arbitrary: only the time is measured.) */
#define _POSIX_C_SOURCE 200112L
#include <immintrin.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define NV 15100
#define N (8 * NV)
#define NL1 (8 * 300)
#define CH 12
static float wf[N] __attribute__((aligned(64)));
static uint16_t wh[N] __attribute__((aligned(64)));
static volatile float sink;

static double now_us(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e6 + (double)t.tv_nsec * 1e-3;
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static float fold(__m256 *a)
{
    float t[8];
    int j;
    for (j = 1; j < CH; ++j) a[0] = _mm256_add_ps(a[0], a[j]);
    _mm256_storeu_ps(t, a[0]);
    return t[0] + t[7];
}

#define PROLOGUE __m256 a[CH]; const __m256 x = _mm256_set1_ps(1e-3f); int j; long i; \
    for (j = 0; j < CH; ++j) a[j] = _mm256_setzero_ps();

static float f32_l2(void)
{
    PROLOGUE
    for (i = 0; i + 8 * CH <= N; i += 8 * CH)
        for (j = 0; j < CH; ++j) a[j] = _mm256_fmadd_ps(_mm256_load_ps(wf + i + 8 * j), x, a[j]);
    return fold(a);
}

static float f32_l1(void)
{
    long r;
    PROLOGUE
    for (r = 0; r < N / NL1; ++r)
        for (i = 0; i + 8 * CH <= NL1; i += 8 * CH)
            for (j = 0; j < CH; ++j) a[j] = _mm256_fmadd_ps(_mm256_load_ps(wf + i + 8 * j), x, a[j]);
    return fold(a);
}

static float f16c_ymm(void)
{
    PROLOGUE
    for (i = 0; i + 8 * CH <= N; i += 8 * CH)
        for (j = 0; j < CH; ++j)
            a[j] = _mm256_fmadd_ps(_mm256_cvtph_ps(_mm_load_si128((const __m128i *)(wh + i + 8 * j))), x, a[j]);
    return fold(a);
}

static float f16c_xmm(void)
{
    __m128 a[CH];
    const __m128 x = _mm_set1_ps(1e-3f);
    int j;
    long i;
    for (j = 0; j < CH; ++j) a[j] = _mm_setzero_ps();
    for (i = 0; i + 4 * CH <= N; i += 4 * CH)
        for (j = 0; j < CH; ++j)
            a[j] = _mm_fmadd_ps(_mm_cvtph_ps(_mm_loadl_epi64((const __m128i *)(wh + i + 4 * j))), x, a[j]);
    for (j = 1; j < CH; ++j) a[0] = _mm_add_ps(a[0], a[j]);
    return _mm_cvtss_f32(a[0]);
}

static float int_3op(void)
{
    const __m256i m = _mm256_set1_epi32((int)0x8fffe000u);
    PROLOGUE
    for (i = 0; i + 8 * CH <= N; i += 8 * CH)
        for (j = 0; j < CH; ++j) {
            __m256i v = _mm256_cvtepi16_epi32(_mm_load_si128((const __m128i *)(wh + i + 8 * j)));
            a[j] = _mm256_fmadd_ps(_mm256_castsi256_ps(_mm256_and_si256(_mm256_slli_epi32(v, 13), m)), x, a[j]);
        }
    return fold(a);
}

static float bf16_1op(void)
{
    const __m256i hm = _mm256_set1_epi32((int)0xffff0000u);
    PROLOGUE
    for (i = 0; i + 8 * CH <= N; i += 8 * CH)
        for (j = 0; j < CH; j += 2) {
            __m256i v = _mm256_load_si256((const __m256i *)(wh + i + 8 * j));
            a[j] = _mm256_fmadd_ps(_mm256_castsi256_ps(_mm256_slli_epi32(v, 16)), x, a[j]);
            a[j + 1] = _mm256_fmadd_ps(_mm256_castsi256_ps(_mm256_and_si256(v, hm)), x, a[j + 1]);
        }
    return fold(a);
}

int main(void)
{
    float (*f[6])(void) = {f32_l2, f32_l1, f16c_ymm, f16c_xmm, int_3op, bf16_1op};
    const char *name[6] = {"f32_L2", "f32_L1", "f16c_ymm", "f16c_xmm", "int_3op", "bf16_1op"};
    static double t[6][1001];
    int r, k;
    for (k = 0; k < N; ++k) {
        wf[k] = (float)(k % 7) * 0.01f;
        wh[k] = (uint16_t)(0x2000 + k % 100);
    }
    for (r = 0; r < 1001; ++r)
        for (k = 0; k < 6; ++k) {
            double t0 = now_us();
            sink = f[k]();
            t[k][r] = now_us() - t0;
        }
    for (k = 0; k < 6; ++k) {
        qsort(t[k], 1001, sizeof(double), cmp);
        printf("%s median_us=%.3f min_us=%.3f\n", name[k], t[k][500], t[k][0]);
    }
    return 0;
}
