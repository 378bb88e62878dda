/* The sampler's inversion of decoded tangent fields, one branch at a time in cache.
 *
 * Built by treegen/geometry/_native.py for one grid: GH rings of GW points.
 * For every branch it adds the mean to the decoded fields, squares them
 * (t |t|, times each row's factor), forms the right-hand side of the normal
 * equations, transforms it around the rings, solves one tridiagonal system
 * per frequency along u, moves the branch into place, transforms back and
 * writes the surface (GH, GW, 3), its ring centroids (GH, 3) and, optionally,
 * its tangent energy, a rescaling of the branch to a given tangent energy, and
 * what validity is judged on (signed volume, lowest height, largest distance
 * from the origin: see treegen/metrics/validity.py). It is the arithmetic of tangent_ring_rhs +
 * rhs_spectrum + translate_spectrum + spectrum_to_surface, with the dense
 * per-frequency inverses replaced by their LU factors.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

/* Floats per vector and vector registers, of the CPU it is built for: vectors wider than the registers
 * (16 floats on AVX2) spill the products' accumulators and run several times slower. */
#if defined(__AVX512F__)
#define VL 16
#define VREGS 32
#elif defined(__AVX__)
#define VL 8
#define VREGS 16
#elif defined(__aarch64__)
#define VL 4
#define VREGS 32
#else
#define VL 4
#define VREGS 16
#endif
#define R (2 * GH - 1)           /* rows: GH-1 u-edges, then GH rings */
#define WP ((GW + 15) / 16 * 16) /* ring length padded to whole vectors of 16 (as the factors are) */
#define NV (WP / VL)
#define DW (WP + VL)             /* stride of the squared rows: room to read one vector past the ring */
/* rows per register block of the products: RB x NV accumulators, NV loaded vectors and one broadcast */
#define RB_FIT ((VREGS - NV - 1) / NV)
#define RB (RB_FIT < 1 ? 1 : (RB_FIT > 8 ? 8 : RB_FIT))

typedef float vf __attribute__((vector_size(4 * VL)));
typedef float vfu __attribute__((vector_size(4 * VL), aligned(4)));

static inline vf ld(const float *p) { return *(const vfu *)p; }
static inline void st(float *p, vf v) { *(vfu *)p = v; }
static inline vf splat(float a) {
    vf v = {0};
    return v + a;
}

/* C[M][WP] = A[M][0..K) (row stride WP) @ B[K][WP] */
static inline void product(const float *restrict A, const float *restrict B, float *restrict C, int64_t M, int K) {
    int64_t i = 0;
    for (; i + RB <= M; i += RB) {
        vf acc[RB][NV];
        for (int r = 0; r < RB; ++r)
            for (int v = 0; v < NV; ++v) acc[r][v] = splat(0.f);
        for (int k = 0; k < K; ++k) {
            vf b[NV];
            for (int v = 0; v < NV; ++v) b[v] = ld(B + k * WP + v * VL);
            for (int r = 0; r < RB; ++r) {
                vf a = splat(A[(i + r) * WP + k]);
                for (int v = 0; v < NV; ++v) acc[r][v] += a * b[v];
            }
        }
        for (int r = 0; r < RB; ++r)
            for (int v = 0; v < NV; ++v) st(C + (i + r) * WP + v * VL, acc[r][v]);
    }
    for (; i < M; ++i) {
        vf acc[NV];
        for (int v = 0; v < NV; ++v) acc[v] = splat(0.f);
        for (int k = 0; k < K; ++k) {
            vf a = splat(A[i * WP + k]);
            for (int v = 0; v < NV; ++v) acc[v] += a * ld(B + k * WP + v * VL);
        }
        for (int v = 0; v < NV; ++v) st(C + i * WP + v * VL, acc[v]);
    }
}

/* Squared rows d (R, 3, DW) of one branch from its tangent fields t_u (GH-1, GW, 3) and t_v (GH, GW, 3),
 * each plus its mean: d[r][c][p + 1] = alpha[r] t_c |t| at point p, d[..][0] = d[..][GW]; returns the tangent energy
 * sum_r weight[r] sum_p |t|^2 (0 without weights). */
static float square_rows(const float *restrict t_u, const float *restrict t_v, const float *restrict mean_u,
                         const float *restrict mean_v, const float *restrict alpha, const float *restrict weight,
                         float *restrict d) {
    float energy = 0.f;
    float s2[WP] __attribute__((aligned(64)));
    for (int r = 0; r < R; ++r) {
        const float *t = r < GH - 1 ? t_u + r * GW * 3 : t_v + (r - (GH - 1)) * GW * 3;
        const float *mu = r < GH - 1 ? mean_u + r * GW * 3 : mean_v + (r - (GH - 1)) * GW * 3;
        float *dx = d + (3 * r) * DW, *dy = dx + DW, *dz = dy + DW;
        float a = alpha[r];
        for (int p = 0; p < GW; ++p) {
            float x = t[3 * p] + mu[3 * p], y = t[3 * p + 1] + mu[3 * p + 1], z = t[3 * p + 2] + mu[3 * p + 2];
            s2[p] = x * x + y * y + z * z;
            float scale = a * sqrtf(s2[p]);
            dx[p + 1] = x * scale;
            dy[p + 1] = y * scale;
            dz[p + 1] = z * scale;
        }
        dx[0] = dx[GW];
        dy[0] = dy[GW];
        dz[0] = dz[GW];
        if (weight) {
            float e = 0.f;
            for (int p = 0; p < GW; ++p) e += s2[p];
            energy += weight[r] * e;
        }
    }
    return energy;
}

/* One ring of a surface (GW * 3 floats) into the output. The output (1.2 GB for 1,000 trees of 100 branches)
 * is not read again here: on x86 it is streamed past the caches, where it is aligned. */
#if defined(__AVX512F__) && (GW * 3) % 16 == 0
#define STREAM 16
#elif defined(__AVX__) && (GW * 3) % 8 == 0
#define STREAM 8
#endif
static inline void write_out(float *restrict q, const float *restrict ring) {
#ifdef STREAM
    if ((uintptr_t)q % (4 * STREAM) == 0) {
        for (int j = 0; j < GW * 3; j += STREAM)
#if STREAM == 16
            _mm512_stream_ps(q + j, _mm512_load_ps(ring + j));
#else
            _mm256_stream_ps(q + j, _mm256_load_ps(ring + j));
#endif
        return;
    }
#endif
    memcpy(q, ring, GW * 3 * sizeof(float));
}

/* The operands of one call (see treegen_ring_invert). */
typedef struct {
    const float *t_u, *t_v, *mean_u, *mean_v, *alpha;
    int64_t n_slots, su_tree, sv_tree;
    const float *fwd, *back, *lower, *pivot_inv, *upper;
    float u00;
    int64_t first_slot;
    float *points;
    int64_t sp_tree, sp_slot;
    float *axes;
    int64_t sa_tree, sa_slot;
    const float *shift, *weight;
    float *energy;
    int64_t se_tree;
    const float *target; /* per branch of the call: the tangent energy to rescale it to, or NULL */
    float *measures;     /* per (tree, slot): volume, lowest z, largest |p|; or NULL */
} operands;

/* 6 x (mean z) x (z part of the vector area) of the triangles (i, j, k), lane by lane. */
static inline vf tri(vf xi, vf yi, vf zi, vf xj, vf yj, vf zj, vf xk, vf yk, vf zk) {
    return (zi + zj + zk) * ((xj - xi) * (yk - yi) - (yj - yi) * (xk - xi));
}

static inline float lanes_sum(vf v) {
    double s = 0.0;
    for (int l = 0; l < VL; ++l) s += v[l];
    return (float)s;
}

/* The signed volume of the branch's closed tube (as treegen.io.mesh meshes it), its lowest z and largest
 * distance from the origin, from its surface f (GH rows of x, y, z planes of WP floats) and ring centroids ax. */
static void measure(const float *restrict f, const float *restrict ax, float *restrict out) {
    float c[3] = {0.f, 0.f, 0.f};
    for (int h = 0; h < GH; ++h)
        for (int k = 0; k < 3; ++k) c[k] += ax[h * 3 + k] / GH;
    float pl[GH][3][WP + VL] __attribute__((aligned(64))); /* planes about the centre, the ring's first point again at GW */
    for (int h = 0; h < GH; ++h)
        for (int k = 0; k < 3; ++k) {
            const float *src = f + (h * 3 + k) * WP;
            for (int w = 0; w < GW; ++w) pl[h][k][w] = src[w] - c[k];
            for (int w = GW; w < WP + VL; ++w) pl[h][k][w] = w == GW ? pl[h][k][0] : 0.f;
        }
    vf zero = splat(0.f), acc = zero, low = splat(INFINITY), far = zero;
    for (int v = 0; v < NV; ++v) {
        int j = v * VL;
        vf live = zero; /* 1 on the ring's points, 0 on the padding */
        for (int l = 0; l < VL; ++l) live[l] = j + l < GW ? 1.f : 0.f;
        for (int h = 0; h < GH; ++h) {
            vf x = ld(pl[h][0] + j), y = ld(pl[h][1] + j), z = ld(pl[h][2] + j);
            vf zc = z + c[2], r2 = (x + c[0]) * (x + c[0]) + (y + c[1]) * (y + c[1]) + zc * zc;
            for (int l = 0; l < VL; ++l)
                if (j + l < GW) {
                    low[l] = zc[l] < low[l] ? zc[l] : low[l];
                    far[l] = r2[l] > far[l] ? r2[l] : far[l];
                }
            if (h == GH - 1) break;
            vf ax_ = x, ay = y, az = z;
            vf bx = ld(pl[h + 1][0] + j), by = ld(pl[h + 1][1] + j), bz = ld(pl[h + 1][2] + j);
            vf cx = ld(pl[h + 1][0] + j + 1), cy = ld(pl[h + 1][1] + j + 1), cz = ld(pl[h + 1][2] + j + 1);
            vf dx = ld(pl[h][0] + j + 1), dy = ld(pl[h][1] + j + 1), dz = ld(pl[h][2] + j + 1);
            acc += live * (tri(ax_, ay, az, bx, by, bz, cx, cy, cz) + tri(ax_, ay, az, cx, cy, cz, dx, dy, dz));
        }
        for (int e = 0; e < 2; ++e) { /* the caps: fans about the end rings' centroids */
            int h = e ? GH - 1 : 0;
            vf ox = splat(ax[h * 3] - c[0]), oy = splat(ax[h * 3 + 1] - c[1]), oz = splat(ax[h * 3 + 2] - c[2]);
            vf rx = ld(pl[h][0] + j), ry = ld(pl[h][1] + j), rz = ld(pl[h][2] + j);
            vf nx = ld(pl[h][0] + j + 1), ny = ld(pl[h][1] + j + 1), nz = ld(pl[h][2] + j + 1);
            vf fan = e ? tri(ox, oy, oz, nx, ny, nz, rx, ry, rz) : tri(ox, oy, oz, rx, ry, rz, nx, ny, nz);
            acc += live * fan;
        }
    }
    float m_low = INFINITY, m_far = 0.f;
    for (int l = 0; l < VL; ++l) {
        m_low = low[l] < m_low ? low[l] : m_low;
        m_far = far[l] > m_far ? far[l] : m_far;
    }
    out[0] = lanes_sum(acc) / 6.f;
    out[1] = m_low;
    out[2] = sqrtf(m_far);
}

/* Floats of one thread's scratch: d (R*3, DW), then rhs, spec, f (GH*3, WP) each; zeroed, so the padding is 0. */
#define SCRATCH (((size_t)R * 3 * DW + (size_t)3 * GH * 3 * WP + 15) / 16 * 16)

/* Branches begin .. end - 1 (tree-major) of one call. */
static void invert_branches(const operands *o, int64_t begin, int64_t end, float *restrict d) {
    float *rhs = d + R * 3 * DW, *spec = rhs + GH * 3 * WP, *f = spec + GH * 3 * WP;
    for (int64_t i = begin; i < end; ++i) {
        int64_t tree = i / o->n_slots, local = i % o->n_slots, slot = o->first_slot + local;
        const float *t_u = o->t_u + tree * o->su_tree + local * (GH - 1) * GW * 3;
        const float *t_v = o->t_v + tree * o->sv_tree + local * GH * GW * 3;
        const float *mean_u = o->mean_u + local * (GH - 1) * GW * 3, *mean_v = o->mean_v + local * GH * GW * 3;
        float e = square_rows(t_u, t_v, mean_u, mean_v, o->alpha, o->weight, d);
        float scale = 1.f; /* t -> a t squares to a^2 F, and the solve is linear in F */
        if (o->target) {
            scale = o->target[i] / (e > 1e-30f ? e : 1e-30f);
            e = o->target[i];
        }
        if (o->weight) o->energy[tree * o->se_tree + slot] = e;
        /* rhs_(h,c)(j) = b_h(j-1) - b_h(j) + a_(h-1)(j) - a_h(j) */
        for (int h = 0; h < GH; ++h)
            for (int c = 0; c < 3; ++c) {
                const float *b = d + ((GH - 1 + h) * 3 + c) * DW;
                float *out = rhs + (h * 3 + c) * WP;
                for (int v = 0; v < NV; ++v) {
                    int j = v * VL;
                    vf acc = ld(b + j) - ld(b + j + 1);
                    if (h >= 1) acc += ld(d + ((h - 1) * 3 + c) * DW + j + 1);
                    if (h <= GH - 2) acc -= ld(d + (h * 3 + c) * DW + j + 1);
                    st(out + j, acc * splat(scale));
                }
            }
        product(rhs, o->fwd, spec, GH * 3, GW);
        /* every frequency's tridiagonal system along u: forward elimination, back substitution */
        for (int h = 1; h < GH; ++h)
            for (int c = 0; c < 3; ++c)
                for (int v = 0; v < NV; ++v) {
                    float *x = spec + (h * 3 + c) * WP + v * VL;
                    st(x, ld(x) - ld(o->lower + h * WP + v * VL) * ld(x - 3 * WP));
                }
        for (int c = 0; c < 3; ++c)
            for (int v = 0; v < NV; ++v) {
                float *x = spec + ((GH - 1) * 3 + c) * WP + v * VL;
                st(x, ld(x) * ld(o->pivot_inv + (GH - 1) * WP + v * VL));
            }
        for (int h = GH - 2; h >= 0; --h)
            for (int c = 0; c < 3; ++c)
                for (int v = 0; v < NV; ++v) {
                    float *x = spec + (h * 3 + c) * WP + v * VL;
                    int m = h * WP + v * VL;
                    st(x, (ld(x) - ld(o->upper + m) * ld(x + 3 * WP)) * ld(o->pivot_inv + m));
                }
        /* the constant mode carries the translation and the ring centroids */
        float *ax = o->axes + tree * o->sa_tree + slot * o->sa_slot;
        for (int h = 0; h < GH; ++h)
            for (int c = 0; c < 3; ++c) {
                float *x0 = spec + (h * 3 + c) * WP;
                if (o->shift) x0[0] += o->shift[i * 3 + c] / o->u00;
                ax[h * 3 + c] = x0[0] * o->u00;
            }
        product(spec, o->back, f, GH * 3, GW);
        if (o->measures) measure(f, ax, o->measures + (tree * o->se_tree + slot) * 3);
        float *out = o->points + tree * o->sp_tree + slot * o->sp_slot;
        for (int h = 0; h < GH; ++h) {
            const float *fx = f + (h * 3) * WP, *fy = fx + WP, *fz = fy + WP;
            float ring[WP * 3] __attribute__((aligned(64)));
            for (int w = 0; w < GW; ++w) {
                ring[3 * w] = fx[w];
                ring[3 * w + 1] = fy[w];
                ring[3 * w + 2] = fz[w];
            }
            write_out(out + h * GW * 3, ring);
        }
    }
#ifdef STREAM
    _mm_sfence(); /* the streamed surfaces are visible before the call returns */
#endif
}

/* 1 where the library was built with OpenMP (treegen_ring_invert then runs n_threads threads), else 0. */
int treegen_ring_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

/* t_u, t_v: the tangent fields of branch (tree t, local slot l) at t_u + t * su_tree + l * (GH-1) GW 3 and
 * t_v + t * sv_tree + l * GH GW 3, each (u-edges or rings, GW, 3), to which the slot's mean_u + l * (GH-1) GW 3
 * and mean_v + l * GH GW 3 are added; alpha (R): the factor of each row's t |t|.
 * fwd (GW, WP): the ring transform, fwd[j][m]; back (GW, WP): its inverse, back[m][w].
 * lower, pivot_inv, upper (GH, WP): LU factors of every frequency's system along u.
 * Output slot of local slot l: first_slot + l; points (t, slot) at points + t * sp_tree + slot * sp_slot,
 * axes at axes + t * sa_tree + slot * sa_slot, energy at energy[t * se_tree + slot] (when weight).
 * shift (n_trees, n_slots, 3) or NULL. target (n_trees, n_slots) or NULL: each branch rescaled to that tangent
 * energy (needs weight; energy then holds the target). measures (trees, se_tree, 3) or NULL: each output branch's
 * signed volume, lowest z and largest distance from the origin, at measures + (t * se_tree + slot) * 3.
 * Returns 0, or -1 where scratch memory could not be had. */
int treegen_ring_invert(const float *t_u, const float *t_v, const float *mean_u, const float *mean_v,
                        const float *alpha, int64_t n_trees, int64_t n_slots, int64_t su_tree, int64_t sv_tree,
                        const float *fwd, const float *back, const float *lower,
                        const float *pivot_inv, const float *upper, float u00, int64_t first_slot,
                        float *points, int64_t sp_tree, int64_t sp_slot, float *axes, int64_t sa_tree,
                        int64_t sa_slot, const float *shift, const float *weight, float *energy, int64_t se_tree,
                        const float *target, float *measures, int n_threads) {
    operands o = {t_u, t_v, mean_u, mean_v, alpha, n_slots, su_tree, sv_tree,
                  fwd, back, lower, pivot_inv, upper, u00,
                  first_slot, points, sp_tree, sp_slot, axes, sa_tree, sa_slot,
                  shift, weight, energy, se_tree, target, measures};
    int64_t n = n_trees * n_slots;
#ifndef _OPENMP
    n_threads = 1;
#endif
    if (n_threads < 1 || n < 2 * (int64_t)n_threads) n_threads = 1;
    float *scratch = aligned_alloc(64, SCRATCH * sizeof(float) * (size_t)n_threads);
    if (!scratch) return -1;
    memset(scratch, 0, SCRATCH * sizeof(float) * (size_t)n_threads);
    if (n_threads == 1) { /* no parallel region: safe in forked workers too */
        invert_branches(&o, 0, n, scratch);
    } else {
#ifdef _OPENMP
#pragma omp parallel num_threads(n_threads)
        {
            int64_t t = omp_get_thread_num(), k = omp_get_num_threads();
            invert_branches(&o, n * t / k, n * (t + 1) / k, scratch + SCRATCH * (size_t)t);
        }
#endif
    }
    free(scratch);
    return 0;
}
