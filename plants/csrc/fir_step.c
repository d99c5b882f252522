/* Batched FIR step on a column-blocked, time-major drive history (float32, AVX2 + FMA).
 *
 * Layout (see plants/fir_kernel.py): buf is (nblk, rows, 16) float32; batch row b lives in block
 * b / 16, column b % 16; the window of block c at write row p is the contiguous (K, 16) slab
 * buf[c, p : p + K, :], K = 5 N (history row lag * 5 + input).  One call, per block: write the new
 * drive sample (5 values per batch row) into rows p .. p + 4, then
 *     out[b, o] = sum_{k = 0}^{K-1} w[o, k] * buf[c, p + k, b % 16]
 * with k ascending, one fused multiply-add per term, starting from 0: the same terms in the same
 * order as the numba kernel (plants/_fir_numba.py), so the results are bit-identical to it.
 * A block's 4 x 16 sums stay in 8 YMM registers while its slab streams through once.
 *
 * Threads: the caller plus a persistent pool of workers (protocol: see "the pool" below).  Chunks
 * of blocks are handed out through one atomic ticket; workers compute theirs into private scratch
 * and the caller copies them, or takes back (and computes) any chunk a worker has not finished in
 * about a chunk's time, so a pre-empted worker never holds a step up.  Every row's sum is computed
 * in the one fixed order by whichever thread does it, so the results do not depend on threads.
 * Idle workers poll for a bounded time (200 us), then sleep on a futex.  A forked child starts with
 * no pool (pthread_atfork) and makes its own on first use.  With a `tune` state the call itself
 * chooses, measured online, between the pool and the caller alone (see tuned_step).
 *
 * Memory: odd calls walk the blocks in reverse, so the slabs touched last (still in cache) are read
 * first, and each slab is prefetched `pf` rows ahead (the hardware prefetcher restarts per block).
 * Measured on a 2-core Zen 1 VM (one 256-bit FMA per cycle per core, ~20 G multiply-adds/s/core,
 * i.e. 20 M plant-steps/s/core at 1000 multiply-adds a row): one core reaches 70-100 % of that at
 * B = 1024 (1 MB window, from L3); at B = 8192 the 8 MB window per step comes mostly from DRAM
 * (~14 GB/s there, one or two threads): ~12 M steps/s on one core, 17-21 M on two (the reversed
 * walk keeps part of the window in the 8 MB L3).
 */
#define _GNU_SOURCE
#ifdef FIR_PYEXT
#define PY_SSIZE_T_CLEAN
#include <Python.h>       /* first, as CPython asks */
#endif
#include <immintrin.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#ifdef __linux__
#include <linux/futex.h>
#include <sys/syscall.h>
#endif

#define BLOCK 16
#define MAX_THREADS 64

#define TARGET __attribute__((target("avx2,fma")))


/* ---------------------------------------------------------------------------------------------- */
/* kernels on blocks c0 .. c1-1 (in the order given by `rev`)                                       */

typedef struct {
    float *buf;           /* (nblk, rows, 16) */
    const float *wt;      /* shared: (K, 4); per row: (nblk, K, 4, 16) */
    const float *drive;   /* (batch, 5) row-major */
    float *out;           /* (batch, 4) row-major */
    int64_t nblk, rows, p, k, batch;
    int per_row;
    int64_t pf;           /* software prefetch distance in history rows (64 B each); 0: none */
    int write;            /* 1: each block writes its drive sample first; 0: already written */
} job_t;

static inline void write_drive(float *slab, const float *d, int n) {
    for (int j = 0; j < n; j++)
        for (int i = 0; i < 5; i++)
            slab[i * BLOCK + j] = d[j * 5 + i];
}

TARGET static inline void store_out(float *out, int n, __m256 a00, __m256 a01, __m256 a10, __m256 a11,
                                    __m256 a20, __m256 a21, __m256 a30, __m256 a31) {
    float t[4][BLOCK] __attribute__((aligned(32)));
    _mm256_store_ps(t[0], a00); _mm256_store_ps(t[0] + 8, a01);
    _mm256_store_ps(t[1], a10); _mm256_store_ps(t[1] + 8, a11);
    _mm256_store_ps(t[2], a20); _mm256_store_ps(t[2] + 8, a21);
    _mm256_store_ps(t[3], a30); _mm256_store_ps(t[3] + 8, a31);
    for (int j = 0; j < n; j++) {
        out[4 * j + 0] = t[0][j];
        out[4 * j + 1] = t[1][j];
        out[4 * j + 2] = t[2][j];
        out[4 * j + 3] = t[3][j];
    }
}

TARGET static void block_shared(const job_t *J, int64_t c) {
    const int64_t b0 = c * BLOCK;
    const int n = (int)(J->batch - b0 < BLOCK ? J->batch - b0 : BLOCK);
    float *slab = J->buf + (c * J->rows + J->p) * BLOCK;
    if (J->write) write_drive(slab, J->drive + b0 * 5, n);
    const float *w = J->wt;
    const int64_t pf = J->pf;
    __m256 a00 = _mm256_setzero_ps(), a01 = a00, a10 = a00, a11 = a00;
    __m256 a20 = a00, a21 = a00, a30 = a00, a31 = a00;
    for (int64_t k = 0; k < J->k; k++) {
        const __m256 x0 = _mm256_loadu_ps(slab + k * BLOCK), x1 = _mm256_loadu_ps(slab + k * BLOCK + 8);
        if (pf) _mm_prefetch((const char *)(slab + (k + pf) * BLOCK), _MM_HINT_T0);
        __m256 wv = _mm256_broadcast_ss(w + 4 * k + 0);
        a00 = _mm256_fmadd_ps(wv, x0, a00); a01 = _mm256_fmadd_ps(wv, x1, a01);
        wv = _mm256_broadcast_ss(w + 4 * k + 1);
        a10 = _mm256_fmadd_ps(wv, x0, a10); a11 = _mm256_fmadd_ps(wv, x1, a11);
        wv = _mm256_broadcast_ss(w + 4 * k + 2);
        a20 = _mm256_fmadd_ps(wv, x0, a20); a21 = _mm256_fmadd_ps(wv, x1, a21);
        wv = _mm256_broadcast_ss(w + 4 * k + 3);
        a30 = _mm256_fmadd_ps(wv, x0, a30); a31 = _mm256_fmadd_ps(wv, x1, a31);
    }
    store_out(J->out + b0 * 4, n, a00, a01, a10, a11, a20, a21, a30, a31);
}

TARGET static void block_per_row(const job_t *J, int64_t c) {
    const int64_t b0 = c * BLOCK;
    const int n = (int)(J->batch - b0 < BLOCK ? J->batch - b0 : BLOCK);
    float *slab = J->buf + (c * J->rows + J->p) * BLOCK;
    if (J->write) write_drive(slab, J->drive + b0 * 5, n);
    const float *w = J->wt + c * J->k * 4 * BLOCK;
    const int64_t pf = J->pf;
    __m256 a00 = _mm256_setzero_ps(), a01 = a00, a10 = a00, a11 = a00;
    __m256 a20 = a00, a21 = a00, a30 = a00, a31 = a00;
    for (int64_t k = 0; k < J->k; k++) {
        const __m256 x0 = _mm256_loadu_ps(slab + k * BLOCK), x1 = _mm256_loadu_ps(slab + k * BLOCK + 8);
        const float *wk = w + k * 4 * BLOCK;
        /* (prefetching the weights too, 4 lines a row, measured no gain: they stream in order) */
        if (pf) _mm_prefetch((const char *)(slab + (k + pf) * BLOCK), _MM_HINT_T0);
        a00 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 0), x0, a00);
        a01 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 8), x1, a01);
        a10 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 16), x0, a10);
        a11 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 24), x1, a11);
        a20 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 32), x0, a20);
        a21 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 40), x1, a21);
        a30 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 48), x0, a30);
        a31 = _mm256_fmadd_ps(_mm256_loadu_ps(wk + 56), x1, a31);
    }
    store_out(J->out + b0 * 4, n, a00, a01, a10, a11, a20, a21, a30, a31);
}

/* chunk i of `nchunk` covers blocks [i * cb, min((i + 1) * cb, nblk)); reversed on odd calls */
static void run_chunk(const job_t *J, int64_t i, int64_t cb, int rev) {
    int64_t c0 = i * cb, c1 = c0 + cb < J->nblk ? c0 + cb : J->nblk;
    if (!rev) {
        for (int64_t c = c0; c < c1; c++) (J->per_row ? block_per_row : block_shared)(J, c);
    } else {
        for (int64_t c = J->nblk - 1 - c0; c >= J->nblk - c1; c--) (J->per_row ? block_per_row : block_shared)(J, c);
    }
}

/* ---------------------------------------------------------------------------------------------- */
/* the pool                                                                                         */
/* Protocol (one job per call; generation g):
 *  caller: close the ticket; publish the job in a seqlock slot; mark every chunk FREE; write the
 *          drive samples of all blocks; open the ticket (g, 0); bump `gen` (wakes sleepers).  It then
 *          claims chunks from the ticket and computes them straight into `out`.  When the ticket is
 *          exhausted, each chunk a worker took is either DONE (its rows are copied from that
 *          worker's scratch) or, if not done within about one chunk's time, STOLEN by a CAS and
 *          computed by the caller.  The caller never waits for a pre-empted worker.
 *  worker: on a new g, count itself in `inflight`, copy the job from the slot and check the
 *          seqlock (else drop it), then claim chunks: CAS FREE -> CLAIMED, compute into its own
 *          scratch, CAS CLAIMED -> DONE (fails if the caller stole it: the result is dropped).  It
 *          writes nothing the caller owns; a late worker only reads the history, which may have
 *          moved on (its result is dropped) but is never freed under it: fir_quiesce(), called
 *          before a history's memory is released, invalidates the slot and waits for `inflight`. */
#define MAX_CHUNKS 64
enum { C_FREE = 0, C_CLAIMED = 1, C_DONE = 2, C_STOLEN = 3 };
#define CST(g, w, code) (((uint64_t)(g) << 32) | ((uint64_t)(w) << 8) | (uint64_t)(code))

typedef struct {
    job_t job;
    int64_t nchunk, cb;
    int rev;
    float *scratch[MAX_THREADS];             /* per worker: (batch, 4) rows of the chunks it computes */
} slot_t;

typedef struct {
    _Atomic uint64_t ticket;                 /* generation << 32 | next chunk to hand out */
    _Atomic uint32_t gen;                    /* futex word of the workers: bumped once per job */
    _Atomic int sleepers;                    /* workers asleep (or about to be) on `gen` */
    _Atomic int inflight;                    /* workers between reading the slot and their last chunk */
    _Atomic uint64_t seq;                    /* seqlock of `slot`: 2g+2 when job g is readable, odd while written */
    slot_t slot;
    _Atomic uint64_t st[MAX_CHUNKS];         /* per chunk: CST(generation, worker, state) */
    float *scratch[MAX_THREADS];             /* the caller's record of the workers' scratch (grown, never freed) */
    int64_t scratch_cap[MAX_THREADS];
    int nworkers;
    pthread_mutex_t busy;                    /* one caller at a time; others run single-threaded */
} pool_t;

typedef struct { pool_t *P; int id; } worker_arg_t;

static pool_t *g_pools[MAX_THREADS + 1];  /* one pool per thread count, made on first use; none in a forked child */
static pthread_mutex_t g_make = PTHREAD_MUTEX_INITIALIZER;
static int g_atfork;
static _Atomic int64_t g_worker_spin_ns = 200000;  /* an idle worker polls this long, then sleeps */
static _Atomic int64_t g_stolen;                    /* chunks the callers took back from workers, all pools */
static _Atomic int64_t g_worker_delay_ns;           /* tests: a worker sleeps this long per chunk (as if pre-empted) */

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

static void futex_wait(_Atomic uint32_t *addr, uint32_t val) {
#ifdef __linux__
    syscall(SYS_futex, (uint32_t *)addr, FUTEX_WAIT_PRIVATE, val, NULL, NULL, 0);
#else
    (void)addr; (void)val; sched_yield();
#endif
}

static void futex_wake(_Atomic uint32_t *addr, int n) {
#ifdef __linux__
    syscall(SYS_futex, (uint32_t *)addr, FUTEX_WAKE_PRIVATE, n, NULL, NULL, 0);
#else
    (void)addr; (void)n;
#endif
}

static inline void cpu_relax(void) { __builtin_ia32_pause(); }

/* claim one chunk index of generation g from the ticket; -1 when none is left (or g moved on) */
static int64_t claim(pool_t *P, uint32_t g, int64_t nchunk) {
    uint64_t t = atomic_load_explicit(&P->ticket, memory_order_acquire);
    for (;;) {
        if ((uint32_t)(t >> 32) != g) return -1;
        int64_t i = (int64_t)(t & 0xffffffffu);
        if (i >= nchunk) return -1;
        if (atomic_compare_exchange_weak_explicit(&P->ticket, &t, t + 1, memory_order_acq_rel, memory_order_acquire))
            return i;
    }
}

static void *worker(void *arg) {
    pool_t *P = ((worker_arg_t *)arg)->P;
    const int id = ((worker_arg_t *)arg)->id;
    free(arg);
    uint32_t seen = atomic_load(&P->gen);
    for (;;) {
        uint32_t g;
        int64_t t0 = now_ns();
        unsigned polls = 0;
        while ((g = atomic_load_explicit(&P->gen, memory_order_acquire)) == seen) {
            cpu_relax();
            if ((++polls & 63) || now_ns() - t0 < atomic_load_explicit(&g_worker_spin_ns, memory_order_relaxed))
                continue;
            atomic_fetch_add(&P->sleepers, 1);              /* seq_cst: pairs with the caller's bump */
            if (atomic_load(&P->gen) == seen) futex_wait(&P->gen, seen);
            atomic_fetch_sub(&P->sleepers, 1);
            t0 = now_ns();
        }
        seen = g;
        atomic_fetch_add(&P->inflight, 1);                  /* seq_cst: pairs with fir_quiesce */
        const uint64_t s1 = atomic_load(&P->seq);
        if (s1 == 2 * (uint64_t)g + 2) {
            slot_t S;
            memcpy(&S, &P->slot, sizeof S);
            atomic_thread_fence(memory_order_acquire);
            if (atomic_load_explicit(&P->seq, memory_order_relaxed) == s1) {  /* a consistent copy of job g */
                job_t J = S.job;
                J.out = S.scratch[id];
                J.write = 0;
                int64_t i;
                while ((i = claim(P, g, S.nchunk)) >= 0) {
                    uint64_t want = CST(g, 0, C_FREE);
                    if (!atomic_compare_exchange_strong(&P->st[i], &want, CST(g, id, C_CLAIMED))) continue;
                    const int64_t delay = atomic_load_explicit(&g_worker_delay_ns, memory_order_relaxed);
                    if (delay > 0) {
                        struct timespec ts = {delay / 1000000000, delay % 1000000000};
                        nanosleep(&ts, NULL);
                    }
                    run_chunk(&J, i, S.cb, S.rev);
                    want = CST(g, id, C_CLAIMED);
                    atomic_compare_exchange_strong_explicit(&P->st[i], &want, CST(g, id, C_DONE),
                                                            memory_order_release, memory_order_relaxed);
                }
            }
        }
        atomic_fetch_sub(&P->inflight, 1);
    }
    return NULL;
}

static void atfork_child(void) {
    /* the workers do not exist in the child: forget the pools (their memory is leaked, not reused) */
    memset(g_pools, 0, sizeof g_pools);
    pthread_mutex_init(&g_make, NULL);
}

static pool_t *get_pool(int threads) {
    pool_t *P = __atomic_load_n(&g_pools[threads], __ATOMIC_ACQUIRE);
    if (P) return P;
    pthread_mutex_lock(&g_make);
    if (!g_atfork) { pthread_atfork(NULL, NULL, atfork_child); g_atfork = 1; }
    if (!(P = g_pools[threads]) && (P = calloc(1, sizeof(pool_t)))) {
        pthread_mutex_init(&P->busy, NULL);
        pthread_attr_t attr;
        pthread_attr_init(&attr);
        pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED);
        pthread_attr_setstacksize(&attr, 256 * 1024);
        for (int t = 1; t < threads; t++) {
            worker_arg_t *a = malloc(sizeof *a);
            pthread_t th;
            if (!a) break;
            a->P = P;
            a->id = t;
            if (pthread_create(&th, &attr, worker, a) != 0) { free(a); break; }
            P->nworkers++;
        }
        pthread_attr_destroy(&attr);
        __atomic_store_n(&g_pools[threads], P, __ATOMIC_RELEASE);
    }
    pthread_mutex_unlock(&g_make);
    return P;
}

/* ---------------------------------------------------------------------------------------------- */
/* entry points                                                                                     */

int fir_cpu_ok(void) {
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}

int fir_block(void) { return BLOCK; }

/* how long idle workers poll before they sleep, and (tests) how long a worker sleeps before each
 * chunk it claimed, as if pre-empted there (nanoseconds; < 0: unchanged) */
void fir_set_spin(int64_t worker_ns, int64_t worker_delay_ns) {
    if (worker_ns >= 0) atomic_store(&g_worker_spin_ns, worker_ns);
    if (worker_delay_ns >= 0) atomic_store(&g_worker_delay_ns, worker_delay_ns);
}

/* chunks taken back from workers so far (all pools): a diagnostic */
int64_t fir_stolen(void) { return atomic_load(&g_stolen); }

/* Make sure no worker of any pool reads memory of a job published so far: call before freeing a
 * history's arrays.  Waits for workers inside a job (a pre-empted one: until it runs again). */
void fir_quiesce(void) {
    for (int t = 0; t <= MAX_THREADS; t++) {
        pool_t *P = __atomic_load_n(&g_pools[t], __ATOMIC_ACQUIRE);
        if (!P) continue;
        pthread_mutex_lock(&P->busy);
        atomic_store(&P->seq, atomic_load(&P->seq) | 1);   /* no worker may start on the last job now */
        for (unsigned polls = 0; atomic_load(&P->inflight) != 0; polls++)
            if (polls < 4096) cpu_relax(); else sched_yield();
        pthread_mutex_unlock(&P->busy);
    }
}

/* One step on `threads` threads (<= 1: the caller alone); returns the chunks the caller ran. */
static int64_t step_on(const job_t *Jin, int threads, int64_t chunk_blocks, int rev) {
    job_t J = *Jin;
    if ((J.nblk + chunk_blocks - 1) / chunk_blocks > MAX_CHUNKS) chunk_blocks = (J.nblk + MAX_CHUNKS - 1) / MAX_CHUNKS;
    const int64_t nchunk = (J.nblk + chunk_blocks - 1) / chunk_blocks;
    pool_t *P = (threads > 1 && nchunk > 1) ? get_pool(threads) : NULL;
    if (!P || P->nworkers == 0 || pthread_mutex_trylock(&P->busy) != 0) {
        J.write = 1;
        for (int64_t i = 0; i < nchunk; i++) run_chunk(&J, i, chunk_blocks, rev);
        return nchunk;
    }
    /* scratch rows for every worker (grown here, between jobs; an old one is left to late workers) */
    for (int w = 1; w <= P->nworkers; w++) {
        if (P->scratch_cap[w] < J.batch * 4) {
            float *sc = aligned_alloc(64, (size_t)((J.batch * 4 * sizeof(float) + 63) / 64 * 64));
            if (!sc) {  /* no memory: this call runs alone */
                pthread_mutex_unlock(&P->busy);
                J.write = 1;
                for (int64_t i = 0; i < nchunk; i++) run_chunk(&J, i, chunk_blocks, rev);
                return nchunk;
            }
            P->scratch[w] = sc;
            P->scratch_cap[w] = J.batch * 4;
        }
    }
    const uint32_t g = atomic_load_explicit(&P->gen, memory_order_relaxed) + 1;
    atomic_store(&P->ticket, ((uint64_t)g << 32) | 0xffffffffu);   /* closed: late claims fail */
    atomic_store(&P->seq, 2 * (uint64_t)g + 1);
    atomic_thread_fence(memory_order_release);                     /* seqlock: odd before the writes */
    J.write = 0;
    P->slot.job = J;
    P->slot.nchunk = nchunk;
    P->slot.cb = chunk_blocks;
    P->slot.rev = rev;
    memcpy(P->slot.scratch, P->scratch, sizeof P->scratch);
    atomic_store_explicit(&P->seq, 2 * (uint64_t)g + 2, memory_order_release);
    for (int64_t i = 0; i < nchunk; i++) atomic_store_explicit(&P->st[i], CST(g, 0, C_FREE), memory_order_relaxed);
    for (int64_t c = 0; c < J.nblk; c++) {                           /* the new sample, every block */
        const int64_t b0 = c * BLOCK;
        write_drive(J.buf + (c * J.rows + J.p) * BLOCK, J.drive + b0 * 5,
                    (int)(J.batch - b0 < BLOCK ? J.batch - b0 : BLOCK));
    }
    atomic_store_explicit(&P->ticket, (uint64_t)g << 32, memory_order_release);
    atomic_store(&P->gen, g);                                        /* seq_cst: pairs with the sleepers count */
    if (atomic_load(&P->sleepers) > 0) futex_wake(&P->gen, MAX_THREADS);

    uint64_t mine_mask = 0;
    int64_t mine = 0, i;
    const int64_t t0 = now_ns();
    while ((i = claim(P, g, nchunk)) >= 0) {
        run_chunk(&J, i, chunk_blocks, rev);
        mine_mask |= 1ull << i;
        mine++;
    }
    /* the workers' chunks: copy the done ones, steal those not done within about a chunk's time */
    int64_t chunk_ns = mine ? (now_ns() - t0) / mine : 20000;
    if (chunk_ns < 2000) chunk_ns = 2000;
    for (i = 0; i < nchunk; i++) {
        if (mine_mask >> i & 1) continue;
        const int64_t deadline = now_ns() + chunk_ns;
        unsigned polls = 0;
        for (;;) {
            uint64_t v = atomic_load_explicit(&P->st[i], memory_order_acquire);
            if ((v & 0xff) == C_DONE) {
                const int w = (int)(v >> 8 & 0xff);
                const int64_t r0 = i * chunk_blocks * BLOCK;
                int64_t r1 = (i + 1) * chunk_blocks * BLOCK;
                if (r1 > J.batch) r1 = J.batch;
                if (rev) {  /* reversed calls: chunk i holds blocks nblk-1-c0 .. nblk-c1 */
                    int64_t c1 = (i + 1) * chunk_blocks < J.nblk ? (i + 1) * chunk_blocks : J.nblk;
                    int64_t lo = (J.nblk - c1) * BLOCK, hi = (J.nblk - i * chunk_blocks) * BLOCK;
                    if (hi > J.batch) hi = J.batch;
                    memcpy(J.out + lo * 4, P->scratch[w] + lo * 4, (size_t)(hi - lo) * 4 * sizeof(float));
                } else {
                    memcpy(J.out + r0 * 4, P->scratch[w] + r0 * 4, (size_t)(r1 - r0) * 4 * sizeof(float));
                }
                break;
            }
            if (((++polls & 15) == 0 && now_ns() >= deadline) || (v & 0xff) == C_FREE) {
                /* FREE: a worker took the ticket but not the chunk yet (pre-empted in between) */
                if ((v & 0xff) == C_FREE && now_ns() < deadline) { cpu_relax(); continue; }
                if (atomic_compare_exchange_strong(&P->st[i], &v, CST(g, 0, C_STOLEN))) {
                    atomic_fetch_add_explicit(&g_stolen, 1, memory_order_relaxed);
                    run_chunk(&J, i, chunk_blocks, rev);
                    mine++;
                    break;
                }
                continue;  /* it changed (done, most likely): look again */
            }
            cpu_relax();
        }
    }
    pthread_mutex_unlock(&P->busy);
    return mine;
}

/* Online choice between the caller alone and the pool, per history (`tune`, 8 int64 the caller
 * keeps, zeros at first).  Every so often TUNE_PROBE calls run on the mode not in use (the first of
 * them, which may pay a worker's wake-up, is not counted); each mode keeps a moving average of its
 * call time, and the faster one is kept.  A probe that loses doubles the gap to the next probe (up
 * to TUNE_MAX_GAP calls), one that wins resets it: on a machine whose other core is busy the pool
 * loses (the worker competes with the caller for CPU time, and chunks it is late with are done
 * twice) and is rarely tried; on an idle one it wins.  When
 * the pool's average falls 25 % behind the caller's alone, the caller takes over at once.  The
 * results are the same either way. */
#define TUNE_PROBE 4
#define TUNE_MIN_GAP 256
#define TUNE_MAX_GAP 16384
enum { T_CALLS, T_MODE, T_EMA0, T_EMA1, T_LAST, T_POOLED, T_NEXT, T_GAP };

static int64_t tuned_step(const job_t *J, int threads, int64_t chunk_blocks, int rev, int64_t *tune) {
    const int64_t n = tune[T_CALLS]++;
    if (n == 0) tune[T_MODE] = 1;                                        /* start pooled, probe alone at once */
    const int64_t probe = n - tune[T_NEXT];                              /* 0 .. TUNE_PROBE-1 while probing */
    const int probing = probe >= 0 && probe < TUNE_PROBE;
    const int mode = probing ? !tune[T_MODE] : (int)tune[T_MODE];
    const int counted = tune[T_LAST] == mode + 1 && (!probing || probe > 0);  /* not the first after a switch */
    const int64_t t0 = now_ns();
    const int64_t mine = step_on(J, mode ? threads : 1, chunk_blocks, rev);
    const int64_t dt = now_ns() - t0;
    int64_t *ema = &tune[T_EMA0 + mode];
    if (probing && probe == 1) *ema = dt;                                /* a fresh estimate per probe */
    else if (counted) {
        const int64_t x = (*ema && dt > 2 * *ema) ? 2 * *ema : dt;       /* a pre-emption counts at most 2x */
        *ema = *ema ? *ema + (x - *ema) / (probing ? 2 : 8) : x;
    }
    tune[T_LAST] = mode + 1;
    tune[T_POOLED] += mode;
    const int64_t other = tune[T_EMA0 + !mode];
    if (probing && probe == TUNE_PROBE - 1) {                            /* the probe's verdict */
        const int wins = other && *ema < other;
        if (wins) tune[T_MODE] = mode;
        tune[T_GAP] = !other ? TUNE_MIN_GAP / 16 : wins ? TUNE_MIN_GAP
                    : (tune[T_GAP] * 2 < TUNE_MAX_GAP ? tune[T_GAP] * 2 : TUNE_MAX_GAP);
        tune[T_NEXT] = n + 1 + tune[T_GAP];
    } else if (!probing && mode && tune[T_EMA0] && tune[T_EMA1] > tune[T_EMA0] + tune[T_EMA0] / 4) {
        tune[T_MODE] = 0;  /* the pool fell behind the caller alone (workers pre-empted): switch now */
        tune[T_GAP] = TUNE_MIN_GAP;
        tune[T_NEXT] = n + 1 + TUNE_MIN_GAP;
    }
    return mine;
}

/* One step of `batch` plants: buf (nblk, rows, 16), write row p, wt (k, 4) shared or
 * (nblk, k, 4, 16) per row, drive (batch, 5), out (batch, 4), all float32 and C-contiguous.
 * threads <= 1: the caller alone; chunk_blocks: blocks per claim; pf: prefetch distance in rows;
 * rev: walk the blocks backwards; tune: NULL (use `threads` as given) or the online choice's
 * state (above).  Returns the number of chunks the caller ran itself. */
int64_t fir_step_f32(float *buf, int64_t nblk, int64_t rows, int64_t p, const float *wt, int64_t k,
                     int per_row, const float *drive, int64_t batch, float *out, int threads,
                     int64_t chunk_blocks, int64_t pf, int rev, int64_t *tune) {
    job_t J = {buf, wt, drive, out, nblk, rows, p, k, batch, per_row, pf, 1};
    if (chunk_blocks < 1) chunk_blocks = 1;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (!tune || threads <= 1) return step_on(&J, threads, chunk_blocks, rev);
    return tuned_step(&J, threads, chunk_blocks, rev, tune);
}

#ifdef FIR_PYEXT
/* ---------------------------------------------------------------------------------------------- */
/* CPython binding (ctypes costs ~5 us a call on this class of machine; this ~0.5 us)               */

static int get_f32(PyObject *o, Py_buffer *v, Py_ssize_t n, int writable, const char *what) {
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) != 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "fir_step: %s must be a C-contiguous%s float32 buffer with %zd values",
                     what, writable ? " writable" : "", n);
        return -1;
    }
    if (v->itemsize != 4 || !v->format || strcmp(v->format, "f") != 0 || v->len != n * 4) {
        PyErr_Format(PyExc_ValueError, "fir_step: %s must be C-contiguous float32 with %zd values", what, n);
        PyBuffer_Release(v);
        return -1;
    }
    return 0;
}

/* step(buf_ptr, nblk, rows, p, wt_ptr, k, per_row, drive, batch, out, threads, chunk_blocks, pf, rev, tune_ptr)
 * buf_ptr, wt_ptr, tune_ptr (0: none): addresses of arrays the caller keeps alive (tune: 8 int64);
 * drive, out: float32 buffers, checked here. */
static PyObject *py_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 15) { PyErr_SetString(PyExc_TypeError, "fir_step.step takes 15 arguments"); return NULL; }
    long long a[15];
    for (int i = 0; i < 15; i++) {
        if (i == 7 || i == 9) continue;
        a[i] = PyLong_AsLongLong(args[i]);
        if (a[i] == -1 && PyErr_Occurred()) return NULL;
    }
    Py_buffer dv, ov;
    if (get_f32(args[7], &dv, (Py_ssize_t)a[8] * 5, 0, "drive") != 0) return NULL;
    if (get_f32(args[9], &ov, (Py_ssize_t)a[8] * 4, 1, "out") != 0) { PyBuffer_Release(&dv); return NULL; }
    int64_t mine;
    Py_BEGIN_ALLOW_THREADS
    mine = fir_step_f32((float *)(intptr_t)a[0], a[1], a[2], a[3], (const float *)(intptr_t)a[4], a[5], (int)a[6],
                        (const float *)dv.buf, a[8], (float *)ov.buf, (int)a[10], a[11], a[12], (int)a[13],
                        (int64_t *)(intptr_t)a[14]);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&dv);
    PyBuffer_Release(&ov);
    return PyLong_FromLongLong(mine);
}

static PyObject *py_set_spin(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) { PyErr_SetString(PyExc_TypeError, "fir_step.set_spin takes 2 arguments"); return NULL; }
    long long w = PyLong_AsLongLong(args[0]), c = PyLong_AsLongLong(args[1]);
    if (PyErr_Occurred()) return NULL;
    fir_set_spin(w, c);
    Py_RETURN_NONE;
}

static PyObject *py_quiesce(PyObject *self, PyObject *unused) {
    (void)self; (void)unused;
    Py_BEGIN_ALLOW_THREADS
    fir_quiesce();
    Py_END_ALLOW_THREADS
    Py_RETURN_NONE;
}

static PyObject *py_stolen(PyObject *self, PyObject *unused) {
    (void)self; (void)unused;
    return PyLong_FromLongLong(fir_stolen());
}

static PyObject *py_cpu_ok(PyObject *self, PyObject *unused) {
    (void)self; (void)unused;
    return PyBool_FromLong(fir_cpu_ok());
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))py_step, METH_FASTCALL, "one FIR step (see fir_step.c)"},
    {"set_spin", (PyCFunction)(void (*)(void))py_set_spin, METH_FASTCALL,
     "set_spin(worker_spin_ns, worker_delay_ns): idle workers' polling; tests: a delay per claimed chunk"},
    {"cpu_ok", py_cpu_ok, METH_NOARGS, "AVX2 and FMA present"},
    {"stolen", py_stolen, METH_NOARGS, "chunks the callers took back from pre-empted workers so far"},
    {"quiesce", py_quiesce, METH_NOARGS, "wait until no worker reads a published job (before freeing a history)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "fir_step_ext", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit_fir_step_ext(void) { return PyModule_Create(&moddef); }
#endif
