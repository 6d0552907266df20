/* Compiled kernels of the transfer's per-pose work; see _native.py (which loads the library built
 * from this file and calls it through ctypes) for what each computes and the numpy path it replaces.
 * setup.py builds it when the package is built, once per x86-64 instruction-set level
 * (DT_BUILD_LEVEL: 1 baseline, 3 x86-64-v3; 0 a generic build elsewhere).
 *
 * Layouts: a batch of T poses is vertex-major, (n, 3, T), so that the (n, 3T) matrix of the sparse
 * products and of the back-substitution has column c*T + t for coordinate c of pose t. Every array
 * is C-ordered; the Python side checks shapes, types and contiguity before each call.
 *
 * Compiled with -ffp-contract=off: no fused multiply-adds, so that stack, spmm and finish give the
 * same bits as the numpy operations they replace (same operations, same order); only the
 * back-substitutions (simplicial and supernodal) and the supernodal factorization, which replace
 * CHOLMOD's and agree with it to round-off, fuse them, written out as fma() (MSUB, MADD) so that
 * every loop of them rounds alike however the compiler vectorises it.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define TINY 0x1p-900
#define HUGE_N2 0x1p900
#define STACK_BLOCK 32

#ifndef DT_BUILD_LEVEL
#define DT_BUILD_LEVEL 0
#endif

/* The instruction-set level this library was compiled for (DT_BUILD_LEVEL). */
int64_t dt_build_level(void) { return DT_BUILD_LEVEL; }

/* The highest x86-64 level that this CPU and the operating system support (the OS's saving of the
 * AVX registers included: libgcc's and compiler-rt's checks read XCR0): 1 (baseline), 2 (x86-64-v2:
 * SSE4.2, POPCNT, ...), 3 (x86-64-v3: AVX2, FMA, BMI2, ...); 0 on other machines. Called in the
 * baseline library only, before a library of a higher level is loaded. */
int64_t dt_cpu_level(void)
{
#if defined(__x86_64__) && defined(__GNUC__)
    __builtin_cpu_init();
#if !defined(__clang__) && __GNUC__ >= 12
    if (__builtin_cpu_supports("x86-64-v3")) return 3;
    if (__builtin_cpu_supports("x86-64-v2")) return 2;
#else /* the level's features that every compiler names; a CPU with these has the others */
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi2"))
        return 3;
    if (__builtin_cpu_supports("sse4.2") && __builtin_cpu_supports("popcnt")) return 2;
#endif
    return 1;
#else
    return 0;
#endif
}

/* XE[v, c, t] = X[t, v, c] for the n vertices; for the m faces the fourth-vertex offsets
 * XE[n + f, :, t] = c / sqrt(|c|), c = (x2 - x1) x (x3 - x1), 0 where |c| = 0. Returns how many
 * (face, pose) with c != 0 have |c|^2 outside [2^-900, 2^900] or not finite: the caller then redoes
 * the offsets on rescaled edges. If ratio is not NULL, also ratio[t, f] = |e|^2 / da0[f] for the
 * offsets e written (summed as numpy's einsum sums them: (e_x^2 + e_y^2) + e_z^2), (T, m). */
int64_t dt_stack(const double *X, int64_t T, int64_t n, const int64_t *F, int64_t m, double *XE,
                 const double *da0, double *ratio)
{
    for (int64_t v = 0; v < n; v++)
        for (int64_t c = 0; c < 3; c++) {
            double *dst = XE + (v * 3 + c) * T;
            for (int64_t t = 0; t < T; t++) dst[t] = X[(t * n + v) * 3 + c];
        }
    int64_t bad = 0;
#ifdef __AVX2__
    /* A face's poses in blocks of STACK_BLOCK: the cross products first, then the offsets of the
     * block in one loop that the compiler vectorises (four square roots and divisions at a time,
     * correctly rounded like the scalar ones): the select of s is a mask of the bits of 1 / norm
     * (+0.0 where norm is 0 or NaN, as below), the range test quiet comparisons, so that the loop
     * has no branch. A quarter faster than the loop below on x86-64-v3 (maintainers/benchmarks.md);
     * on the baseline's two-lane SSE2 it is slower, so the baseline keeps the loop below. */
    double cxb[STACK_BLOCK], cyb[STACK_BLOCK], czb[STACK_BLOCK];
    for (int64_t f = 0; f < m; f++) {
        const int64_t a = F[3 * f], b = F[3 * f + 1], d = F[3 * f + 2];
        double *e = XE + (n + f) * 3 * T;
        for (int64_t t0 = 0; t0 < T; t0 += STACK_BLOCK) {
            const int64_t nb = T - t0 < STACK_BLOCK ? T - t0 : STACK_BLOCK;
            for (int64_t j = 0; j < nb; j++) {
                const double *P = X + (t0 + j) * n * 3;
                const double ax = P[3 * a], ay = P[3 * a + 1], az = P[3 * a + 2];
                const double x1 = P[3 * b] - ax, y1 = P[3 * b + 1] - ay, z1 = P[3 * b + 2] - az;
                const double x2 = P[3 * d] - ax, y2 = P[3 * d + 1] - ay, z2 = P[3 * d + 2] - az;
                cxb[j] = y1 * z2 - z1 * y2;
                cyb[j] = z1 * x2 - x1 * z2;
                czb[j] = x1 * y2 - y1 * x2;
            }
            double *restrict ex = e + t0, *restrict ey = e + T + t0, *restrict ez = e + 2 * T + t0;
            for (int64_t j = 0; j < nb; j++) {
                const double cx = cxb[j], cy = cyb[j], cz = czb[j];
                const double n2 = cx * cx + cy * cy + cz * cz;
                bad += !(isgreaterequal(n2, TINY) & islessequal(n2, HUGE_N2)) &
                       !((cx == 0.0) & (cy == 0.0) & (cz == 0.0));
                const double norm = sqrt(sqrt(n2));
                const double inv = 1.0 / norm;
                uint64_t bits;
                memcpy(&bits, &inv, sizeof bits);
                bits &= -(uint64_t)((norm != 0.0) & (norm == norm)); /* norm > 0, quietly */
                double s;
                memcpy(&s, &bits, sizeof s);
                ex[j] = cx * s;
                ey[j] = cy * s;
                ez[j] = cz * s;
            }
            if (ratio)
                for (int64_t j = 0; j < nb; j++)
                    ratio[(t0 + j) * m + f] = (ex[j] * ex[j] + ey[j] * ey[j] + ez[j] * ez[j]) / da0[f];
        }
    }
#else
    for (int64_t f = 0; f < m; f++) {
        const int64_t a = F[3 * f], b = F[3 * f + 1], d = F[3 * f + 2];
        double *e = XE + (n + f) * 3 * T;
        for (int64_t t = 0; t < T; t++) {
            const double *P = X + t * n * 3;
            const double ax = P[3 * a], ay = P[3 * a + 1], az = P[3 * a + 2];
            const double x1 = P[3 * b] - ax, y1 = P[3 * b + 1] - ay, z1 = P[3 * b + 2] - az;
            const double x2 = P[3 * d] - ax, y2 = P[3 * d + 1] - ay, z2 = P[3 * d + 2] - az;
            const double cx = y1 * z2 - z1 * y2;
            const double cy = z1 * x2 - x1 * z2;
            const double cz = x1 * y2 - y1 * x2;
            const double n2 = cx * cx + cy * cy + cz * cz;
            if (!(n2 >= TINY && n2 <= HUGE_N2) && !(cx == 0.0 && cy == 0.0 && cz == 0.0)) bad++;
            const double norm = sqrt(sqrt(n2));
            const double s = norm > 0 ? 1.0 / norm : 0.0;
            const double ex = cx * s, ey = cy * s, ez = cz * s;
            e[t] = ex;
            e[T + t] = ey;
            e[2 * T + t] = ez;
            if (ratio) ratio[t * m + f] = (ex * ex + ey * ey + ez * ez) / da0[f];
        }
    }
#endif
    return bad;
}

/* R = M XE + b0 (x) 1_T for M (rows, N): R[r, c*T + t] = sum_q M[r, q] XE[q, c*T + t] (in the
 * order of the row's entries, as scipy's CSR product sums them), then + b0[r, c] where b0[r, c] != 0.
 * M in CSR (indptr, indices, data); XE (N, k), R (rows, k), k = 3T, b0 (rows, 3). */
void dt_spmm(const int64_t *indptr, const int64_t *indices, const double *data, const double *XE,
             int64_t k, const double *b0, double *R, int64_t rows)
{
    const int64_t T = k / 3;
    for (int64_t r = 0; r < rows; r++) {
        double *restrict out = R + r * k;
        for (int64_t c = 0; c < k; c++) out[c] = 0.0;
        for (int64_t q = indptr[r]; q < indptr[r + 1]; q++) {
            const double m = data[q];
            const double *restrict x = XE + indices[q] * k;
            for (int64_t c = 0; c < k; c++) out[c] += m * x[c];
        }
        for (int64_t c = 0; c < 3; c++) {
            const double b = b0[3 * r + c];
            if (b != 0.0)
                for (int64_t t = 0; t < T; t++) out[c * T + t] += b;
        }
    }
}

/* a - l * x: one fused multiply-add where the target has them (one rounding), else a product and a
 * difference; written out, so that every loop of dt_solve, scalar or vectorised, does the same. */
#ifdef __FMA__
#define MSUB(a, l, x) fma(-(l), (x), (a))
#else
#define MSUB(a, l, x) ((a) - (l) * (x))
#endif

/* The two sweeps of dt_solve on k columns; KW is k itself (a constant, for the narrow blocks that
 * get their own loops) or the variable k. Each column sees the same operations whatever k is. */
#define SOLVE_SWEEPS(KW)                                                                          \
    for (int64_t j = 0; j < n; j++) {                                                            \
        double *restrict yj = Y + j * (KW);                                                      \
        const double d = 1.0 / Lx[Lp[j]];                                                        \
        for (int64_t c = 0; c < (KW); c++) {                                                     \
            tj[c] = yj[c] * d;                                                                   \
            yj[c] = tj[c];                                                                       \
        }                                                                                        \
        for (int32_t q = Lp[j] + 1; q < Lp[j + 1]; q++) {                                        \
            double *restrict yi = Y + (int64_t)Li[q] * (KW);                                     \
            const double l = Lx[q];                                                              \
            for (int64_t c = 0; c < (KW); c++) yi[c] = MSUB(yi[c], l, tj[c]);                     \
        }                                                                                        \
    }                                                                                            \
    for (int64_t j = n - 1; j >= 0; j--) {                                                       \
        double *restrict yj = Y + j * (KW);                                                      \
        for (int64_t c = 0; c < (KW); c++) tj[c] = yj[c];                                        \
        for (int32_t q = Lp[j] + 1; q < Lp[j + 1]; q++) {                                        \
            const double *restrict yi = Y + (int64_t)Li[q] * (KW);                               \
            const double l = Lx[q];                                                              \
            for (int64_t c = 0; c < (KW); c++) tj[c] = MSUB(tj[c], l, yi[c]);                     \
        }                                                                                        \
        const double d = 1.0 / Lx[Lp[j]];                                                        \
        for (int64_t c = 0; c < (KW); c++) yj[c] = tj[c] * d;                                    \
    }

/* Y <- (L L^T)^-1 Y in place, Y (n, k), for a simplicial factor L in packed CSC (column j in
 * Lp[j] .. Lp[j + 1] - 1, its diagonal first): forward L y = b column by column (y_j = b_j / L_jj,
 * then b_i -= L_ij y_j below it), back L^T z = y row by row (z_j = (y_j - sum_i L_ij z_i) / L_jj),
 * each step on a whole row of k columns. One to four columns, and the widths of the transfer's
 * threaded chunks (3 T for T <= 16 poses, transfer._NATIVE_POSES), have loops of their own width:
 * unrolled, with no remainder loop, they run 10-25 % faster than the loop of variable width
 * (maintainers/benchmarks.md). Returns -1 if the work row cannot be allocated. */
int dt_solve(const int32_t *Lp, const int32_t *Li, const double *Lx, int64_t n, double *Y, int64_t k)
{
    double small[4];
    double *restrict tj = k <= 4 ? small : malloc((size_t)k * sizeof(double));
    if (!tj) return -1;
    switch (k) {
    case 0: break;
    case 1: { SOLVE_SWEEPS(1) } break;
    case 2: { SOLVE_SWEEPS(2) } break;
    case 3: { SOLVE_SWEEPS(3) } break;
    case 4: { SOLVE_SWEEPS(4) } break;
    case 6: { SOLVE_SWEEPS(6) } break;
    case 9: { SOLVE_SWEEPS(9) } break;
    case 12: { SOLVE_SWEEPS(12) } break;
    case 15: { SOLVE_SWEEPS(15) } break;
    case 18: { SOLVE_SWEEPS(18) } break;
    case 21: { SOLVE_SWEEPS(21) } break;
    case 24: { SOLVE_SWEEPS(24) } break;
    case 27: { SOLVE_SWEEPS(27) } break;
    case 30: { SOLVE_SWEEPS(30) } break;
    case 33: { SOLVE_SWEEPS(33) } break;
    case 36: { SOLVE_SWEEPS(36) } break;
    case 39: { SOLVE_SWEEPS(39) } break;
    case 42: { SOLVE_SWEEPS(42) } break;
    case 45: { SOLVE_SWEEPS(45) } break;
    case 48: { SOLVE_SWEEPS(48) } break;
    default: { SOLVE_SWEEPS(k) } break;
    }
    if (k > 4) free(tj);
    return 0;
}

/* One supernode s of dt_super_sweep on the W columns of Y at c0 (W a constant; ld = k, Y's row
 * stride), over CHOLMOD's supernodal layout: s holds the columns super[s] .. super[s + 1] - 1 of L
 * (nc of them) and the rows sidx[pi[s]] .. (nr of them, its own columns first), a dense nr x nc
 * column-major block at Lx + px[s].
 * Forward (L y = b): the diagonal triangle column by column (y_j = b_j / L_jj, then b_i -= L_ij y_j
 * for the rows i > j of the block), then the rows below it, four columns at a time (b_r -= L_rj y_j
 * for j in column order). Back (L^T z = y): each column's products with the rows below the block,
 * four columns at a time (t_j -= L_rj z_r in row order), then the diagonal triangle from its last
 * column (z_j = (t_j - sum_{i>j} L_ij z_i) / L_jj). The grouping depends on the supernode only, so
 * each column of Y sees the same operations whatever k is and however it is cut into widths. */
#define SUPER_NODE(W)                                                                             \
    do {                                                                                         \
        double *restrict Yk = Y + k1 * ld + c0;                                                  \
        if (!back) {                                                                             \
            for (int64_t j = 0; j < nc; j++) {                                                   \
                const double *restrict col = Ls + j * nr;                                        \
                double *restrict yj = Yk + j * ld;                                               \
                const double d = 1.0 / col[j];                                                   \
                for (int64_t c = 0; c < (W); c++) yj[c] *= d;                                    \
                for (int64_t i = j + 1; i < nc; i++) {                                           \
                    double *restrict yi = Yk + i * ld;                                           \
                    const double l = col[i];                                                     \
                    for (int64_t c = 0; c < (W); c++) yi[c] = MSUB(yi[c], l, yj[c]);              \
                }                                                                                \
            }                                                                                    \
            int64_t j = 0;                                                                       \
            for (; j + 4 <= nc; j += 4) {                                                        \
                const double *restrict l0 = Ls + j * nr, *restrict l1 = l0 + nr;                 \
                const double *restrict l2 = l1 + nr, *restrict l3 = l2 + nr;                     \
                const double *restrict y0 = Yk + j * ld, *restrict y1 = y0 + ld;                 \
                const double *restrict y2 = y1 + ld, *restrict y3 = y2 + ld;                     \
                for (int64_t i = nc; i < nr; i++) {                                              \
                    double *restrict yi = Y + (int64_t)rows[i] * ld + c0;                        \
                    for (int64_t c = 0; c < (W); c++) {                                          \
                        double v = MSUB(yi[c], l0[i], y0[c]);                                    \
                        v = MSUB(v, l1[i], y1[c]);                                               \
                        v = MSUB(v, l2[i], y2[c]);                                               \
                        yi[c] = MSUB(v, l3[i], y3[c]);                                           \
                    }                                                                            \
                }                                                                                \
            }                                                                                    \
            for (; j < nc; j++) {                                                                \
                const double *restrict l0 = Ls + j * nr, *restrict y0 = Yk + j * ld;             \
                for (int64_t i = nc; i < nr; i++) {                                              \
                    double *restrict yi = Y + (int64_t)rows[i] * ld + c0;                        \
                    for (int64_t c = 0; c < (W); c++) yi[c] = MSUB(yi[c], l0[i], y0[c]);          \
                }                                                                                \
            }                                                                                    \
            break;                                                                               \
        }                                                                                        \
        double acc[4 * (W)];                                                                     \
        int64_t j = 0;                                                                           \
        for (; j + 4 <= nc; j += 4) {                                                            \
            const double *restrict l0 = Ls + j * nr, *restrict l1 = l0 + nr;                     \
            const double *restrict l2 = l1 + nr, *restrict l3 = l2 + nr;                         \
            for (int64_t u = 0; u < 4; u++)                                                      \
                for (int64_t c = 0; c < (W); c++) acc[u * (W) + c] = Yk[(j + u) * ld + c];       \
            for (int64_t i = nc; i < nr; i++) {                                                  \
                const double *restrict yi = Y + (int64_t)rows[i] * ld + c0;                      \
                for (int64_t c = 0; c < (W); c++) {                                              \
                    acc[c] = MSUB(acc[c], l0[i], yi[c]);                                         \
                    acc[(W) + c] = MSUB(acc[(W) + c], l1[i], yi[c]);                             \
                    acc[2 * (W) + c] = MSUB(acc[2 * (W) + c], l2[i], yi[c]);                     \
                    acc[3 * (W) + c] = MSUB(acc[3 * (W) + c], l3[i], yi[c]);                     \
                }                                                                                \
            }                                                                                    \
            for (int64_t u = 0; u < 4; u++)                                                      \
                for (int64_t c = 0; c < (W); c++) Yk[(j + u) * ld + c] = acc[u * (W) + c];       \
        }                                                                                        \
        for (; j < nc; j++) {                                                                    \
            const double *restrict l0 = Ls + j * nr;                                             \
            double *restrict y0 = Yk + j * ld;                                                   \
            for (int64_t c = 0; c < (W); c++) acc[c] = y0[c];                                    \
            for (int64_t i = nc; i < nr; i++) {                                                  \
                const double *restrict yi = Y + (int64_t)rows[i] * ld + c0;                      \
                for (int64_t c = 0; c < (W); c++) acc[c] = MSUB(acc[c], l0[i], yi[c]);            \
            }                                                                                    \
            for (int64_t c = 0; c < (W); c++) y0[c] = acc[c];                                    \
        }                                                                                        \
        for (int64_t j = nc - 1; j >= 0; j--) {                                                  \
            const double *restrict col = Ls + j * nr;                                            \
            double *restrict yj = Yk + j * ld;                                                   \
            for (int64_t c = 0; c < (W); c++) acc[c] = yj[c];                                    \
            for (int64_t i = j + 1; i < nc; i++) {                                               \
                const double *restrict yi = Yk + i * ld;                                         \
                const double l = col[i];                                                         \
                for (int64_t c = 0; c < (W); c++) acc[c] = MSUB(acc[c], l, yi[c]);                \
            }                                                                                    \
            const double d = 1.0 / col[j];                                                       \
            for (int64_t c = 0; c < (W); c++) yj[c] = acc[c] * d;                                \
        }                                                                                        \
    } while (0)

#define WIDE 256

/* The forward (back = 0: L y = b) or back (back = 1: L^T z = y) sweep, in place on Y (k columns; its
 * rows those of L and any rows sidx names beyond them), over the supernodes list[0 .. nl) of a
 * supernodal factor in CHOLMOD's layout (super, pi, px, the row indices sidx and the values Lx; see
 * SUPER_NODE): forward in the list's order, back from its last. Each supernode is applied, while its
 * block is in cache, to eight columns at a time, then four, then the one to three left; to up to
 * WIDE columns at a time where k > 12. */
void dt_super_sweep(const int32_t *super, const int32_t *pi, const int32_t *px, const int32_t *sidx,
                    const double *Lx, const int32_t *list, int64_t nl, double *Y, int64_t k, int back)
{
    const int64_t ld = k;
    for (int64_t q = 0; q < nl; q++) {
        const int64_t s = list[back ? nl - 1 - q : q];
        const int64_t k1 = super[s], nc = super[s + 1] - k1, nr = pi[s + 1] - pi[s];
        const int32_t *restrict rows = sidx + pi[s];
        const double *restrict Ls = Lx + px[s];
        int64_t c0 = 0;
        if (k > 12) { /* wide blocks: the inner loops over up to WIDE columns at once */
            for (; c0 < k; c0 += WIDE) {
                const int64_t w = k - c0 < WIDE ? k - c0 : WIDE;
                SUPER_NODE(w);
            }
            continue;
        }
        for (; c0 + 8 <= k; c0 += 8) SUPER_NODE(8);
        for (; c0 + 4 <= k; c0 += 4) SUPER_NODE(4);
        switch (k - c0) {
        case 1: SUPER_NODE(1); break;
        case 2: SUPER_NODE(2); break;
        case 3: SUPER_NODE(3); break;
        default: break;
        }
    }
}

/* The numeric supernodal Cholesky factorization P K P^T = L L^T on CHOLMOD's symbolic analysis (the
 * layout of dt_super_sweep), for linalg._super_factor: the supernodes in a list (one subtree group,
 * or the top set), each assembled from K, its block factored, and its update L2 L2^T (L2: its rows
 * below the diagonal block) subtracted from the supernodes of its rows ("right-looking"). The dense
 * steps of blocks of at least SF_BLAS_MIN multiply-adds call the BLAS and LAPACK routines whose
 * addresses blas[] holds (dgemm, dsyrk, dtrsm, dpotrf: Fortran calling convention, the hidden
 * lengths of the character arguments passed); smaller ones, or all when blas is NULL, are the loops
 * below. Which is used depends on the block's shape only, so the factor's bits depend on the
 * structure, not on how many threads run the groups. */
#define SF_BLAS_MIN 16384

typedef void (*dgemm_f)(const char *, const char *, const int *, const int *, const int *, const double *,
                        const double *, const int *, const double *, const int *, const double *, double *,
                        const int *, size_t, size_t);
typedef void (*dsyrk_f)(const char *, const char *, const int *, const int *, const double *, const double *,
                        const int *, const double *, double *, const int *, size_t, size_t);
typedef void (*dtrsm_f)(const char *, const char *, const char *, const char *, const int *, const int *,
                        const double *, const double *, const int *, double *, const int *, size_t, size_t,
                        size_t, size_t);
typedef void (*dpotrf_f)(const char *, const int *, double *, const int *, int *, size_t);

/* a + l * x, fused where the target has fma (as MSUB). */
#ifdef __FMA__
#define MADD(a, l, x) fma((l), (x), (a))
#else
#define MADD(a, l, x) ((a) + (l) * (x))
#endif

/* Where each entry of K's lower triangle (CSC Ap, Ai, n columns, int32; rows >= column) goes in Lx:
 * entry (i, j) is entry (r, c) = (max, min)(iperm[i], iperm[j]) of P K P^T, in the column c - super[s]
 * of the supernode s holding column c, at the place of row r among its rows. The entries come out
 * bucketed by supernode: those of s are src[aptr[s]] .. src[aptr[s + 1] - 1] (indices into K's lower
 * arrays) with dest[] their indices in Lx. Returns 0, -1 if a row is not among its supernode's rows
 * (not the structure of an analysis of this K), -2 if the work arrays cannot be allocated. */
int64_t dt_super_dest(int64_t n, int64_t ns, const int32_t *super, const int32_t *pi, const int32_t *px,
                      const int32_t *sidx, const int32_t *iperm, const int32_t *Ap, const int32_t *Ai,
                      int64_t *aptr, int64_t *src, int64_t *dest)
{
    int32_t *colsn = malloc((size_t)(n > 0 ? n : 1) * sizeof(int32_t));
    int32_t *map = malloc((size_t)(n > 0 ? n : 1) * sizeof(int32_t));
    int64_t *next = malloc((size_t)(ns + 1) * sizeof(int64_t));
    int64_t err = 0;
    if (!colsn || !map || !next) { err = -2; goto done; }
    for (int64_t i = 0; i < n; i++) map[i] = -1;
    for (int64_t s = 0; s < ns; s++)
        for (int64_t j = super[s]; j < super[s + 1]; j++) colsn[j] = (int32_t)s;
    for (int64_t s = 0; s <= ns; s++) aptr[s] = 0;
    for (int64_t j = 0; j < n; j++)
        for (int64_t q = Ap[j]; q < Ap[j + 1]; q++) {
            const int32_t a = iperm[Ai[q]], b = iperm[j];
            aptr[colsn[a < b ? a : b] + 1]++;
        }
    for (int64_t s = 0; s < ns; s++) aptr[s + 1] += aptr[s];
    for (int64_t s = 0; s < ns; s++) next[s] = aptr[s];
    for (int64_t j = 0; j < n; j++)
        for (int64_t q = Ap[j]; q < Ap[j + 1]; q++) {
            const int32_t a = iperm[Ai[q]], b = iperm[j];
            const int32_t r = a > b ? a : b, c = a < b ? a : b;
            const int64_t e = next[colsn[c]]++;
            src[e] = q;
            dest[e] = ((int64_t)r << 32) | (int64_t)(uint32_t)c; /* (r, c) until the last pass */
        }
    for (int64_t s = 0; s < ns; s++) {
        const int64_t nr = pi[s + 1] - pi[s];
        const int32_t *rows = sidx + pi[s];
        for (int64_t p = 0; p < nr; p++) map[rows[p]] = (int32_t)p;
        for (int64_t e = aptr[s]; e < aptr[s + 1]; e++) {
            const int32_t r = (int32_t)(dest[e] >> 32), c = (int32_t)(dest[e] & 0xffffffff);
            const int32_t p = map[r];
            if (p < 0 || p >= nr || rows[p] != r) { err = -1; goto done; }
            dest[e] = (int64_t)px[s] + (int64_t)(c - super[s]) * nr + p;
        }
    }
done:
    free(colsn);
    free(map);
    free(next);
    return err;
}

/* The blocks of the supernodes in list zeroed and K's values put in (Lx[dest[e]] = ax[src[e]], the
 * buckets of dt_super_dest); where U0 is given, the supernodes with tslot[s] >= 0 then receive the two
 * groups' updates gathered apart, (K + U0) + U1 entry by entry (U0 + tslot[s]: a block of s's shape). */
void dt_super_assemble(const int32_t *super, const int32_t *pi, const int32_t *px, double *Lx,
                       const int32_t *list, int64_t nl, const int64_t *aptr, const int64_t *src,
                       const int64_t *dest, const double *ax, const int64_t *tslot, const double *U0,
                       const double *U1)
{
    for (int64_t q = 0; q < nl; q++) {
        const int64_t s = list[q];
        const int64_t size = (int64_t)(super[s + 1] - super[s]) * (pi[s + 1] - pi[s]);
        double *restrict B = Lx + px[s];
        for (int64_t i = 0; i < size; i++) B[i] = 0.0;
        for (int64_t e = aptr[s]; e < aptr[s + 1]; e++) Lx[dest[e]] = ax[src[e]];
        if (U0 && tslot[s] >= 0) {
            const double *restrict u0 = U0 + tslot[s], *restrict u1 = U1 + tslot[s];
            for (int64_t i = 0; i < size; i++) B[i] += u0[i];
            for (int64_t i = 0; i < size; i++) B[i] += u1[i];
        }
    }
}

/* Supernode s's block (nr x nc, column-major, its updates received): the diagonal block's Cholesky
 * factor L11 (lower) and the rows below it L2 <- L2 L11^-T. The loops: column by column, left-looking
 * (column j minus L_jk times column k for k < j, over all nr rows; then the pivot's square root and
 * the rows below divided by it). Returns 0, or 1 + the column of L whose pivot is not positive (or not
 * a number). */
int64_t dt_super_panel(const int32_t *super, const int32_t *pi, const int32_t *px, double *Lx, int64_t s,
                       const void *const *blas)
{
    const int64_t k1 = super[s], nc = super[s + 1] - k1, nr = pi[s + 1] - pi[s], m = nr - nc;
    double *restrict L = Lx + px[s];
    if (blas && nc * nc * nr >= SF_BLAS_MIN) {
        int n_ = (int)nc, ld = (int)nr, m_ = (int)m, info = 0;
        const double one = 1.0;
        ((dpotrf_f)blas[3])("L", &n_, L, &ld, &info, 1);
        if (info != 0) return k1 + (info > 0 ? info : 1);
        for (int64_t j = 0; j < nc; j++) /* dpotrf lets a NaN through: its pivots are checked */
            if (!(L[j * nr + j] > 0.0)) return k1 + j + 1;
        if (m > 0) ((dtrsm_f)blas[2])("R", "L", "T", "N", &m_, &n_, &one, L, &ld, L + nc, &ld, 1, 1, 1, 1);
        return 0;
    }
    for (int64_t j = 0; j < nc; j++) {
        double *restrict col = L + j * nr;
        int64_t k = 0;
        for (; k + 4 <= j; k += 4) { /* four columns per pass over column j, in their order */
            const double *restrict c0 = L + k * nr, *restrict c1 = c0 + nr;
            const double *restrict c2 = c1 + nr, *restrict c3 = c2 + nr;
            const double l0 = c0[j], l1 = c1[j], l2 = c2[j], l3 = c3[j];
            for (int64_t i = j; i < nr; i++)
                col[i] = MSUB(MSUB(MSUB(MSUB(col[i], l0, c0[i]), l1, c1[i]), l2, c2[i]), l3, c3[i]);
        }
        for (; k < j; k++) {
            const double *restrict ck = L + k * nr;
            const double l = ck[j];
            for (int64_t i = j; i < nr; i++) col[i] = MSUB(col[i], l, ck[i]);
        }
        const double d = col[j];
        if (!(d > 0.0)) return k1 + j + 1;
        const double r = sqrt(d);
        col[j] = r;
        for (int64_t i = j + 1; i < nr; i++) col[i] /= r;
    }
    return 0;
}

/* Columns ca .. cb - 1 of supernode s's update C = L2 L2^T (m x m, m its rows below the diagonal
 * block; the lower triangle, column c from row c), subtracted from the supernodes that hold those
 * columns, each entry at its row's place among the target's rows (found by walking both sorted row
 * lists); into U + tslot[t] instead of the factor for a target t with tslot[t] >= 0 when U is given.
 * C's columns are computed first into W ((m - ca) x (cb - ca) doubles; the loops: each column a sum
 * over L2's columns in order); rel: m ints. Two calls on disjoint column ranges write disjoint
 * entries. Returns 0, or -1 if a row of s is not among its target's rows. */
int64_t dt_super_update(const int32_t *super, const int32_t *pi, const int32_t *px, const int32_t *sidx,
                        double *Lx, int64_t ns, int64_t s, int64_t ca, int64_t cb, const int64_t *tslot,
                        double *U, double *W, int32_t *rel, const void *const *blas)
{
    const int64_t k1 = super[s], nc = super[s + 1] - k1, nr = pi[s + 1] - pi[s], m = nr - nc;
    if (cb > m) cb = m;
    if (ca >= cb) return 0;
    const int32_t *restrict R = sidx + pi[s] + nc;
    const double *restrict X = Lx + px[s] + nc; /* L2, leading dimension nr */
    const int64_t mw = m - ca, q = cb - ca;
    if (blas && q * mw * nc >= SF_BLAS_MIN) {
        int q_ = (int)q, k_ = (int)nc, ld = (int)nr, lw = (int)mw, rest = (int)(m - cb);
        const double one = 1.0, zero = 0.0;
        ((dsyrk_f)blas[1])("L", "N", &q_, &k_, &one, X + ca, &ld, &zero, W, &lw, 1, 1);
        if (rest > 0)
            ((dgemm_f)blas[0])("N", "T", &rest, &q_, &k_, &one, X + cb, &ld, X + ca, &ld, &zero, W + q, &lw,
                               1, 1);
    } else {
        /* C_rc = sum_k X_rk X_ck in the order of k from 0, fused: 4 x 4 entries at a time where
         * rows and columns come in fours, one at a time at the edges (the same operations). */
        int64_t c = ca;
        for (; c + 4 <= cb; c += 4) {
            double *restrict w = W + (c - ca) * mw - ca;
            int64_t r = c;
            for (; r + 4 <= m; r += 4) {
                double acc[16] = {0.0};
                for (int64_t k = 0; k < nc; k++) {
                    const double *restrict xk = X + k * nr;
                    for (int64_t u = 0; u < 4; u++)
                        for (int64_t v = 0; v < 4; v++) acc[u * 4 + v] = MADD(acc[u * 4 + v], xk[c + u], xk[r + v]);
                }
                for (int64_t u = 0; u < 4; u++)
                    for (int64_t v = 0; v < 4; v++) w[u * mw + r + v] = acc[u * 4 + v];
            }
            for (; r < m; r++)
                for (int64_t u = 0; u < 4; u++) {
                    double a = 0.0;
                    for (int64_t k = 0; k < nc; k++) a = MADD(a, X[k * nr + c + u], X[k * nr + r]);
                    w[u * mw + r] = a;
                }
        }
        for (; c < cb; c++) {
            double *restrict w = W + (c - ca) * mw - ca;
            for (int64_t r = c; r < m; r++) w[r] = 0.0;
            for (int64_t k = 0; k < nc; k++) {
                const double *restrict xk = X + k * nr;
                const double a = xk[c];
                for (int64_t r = c; r < m; r++) w[r] = MADD(w[r], a, xk[r]);
            }
        }
    }
    for (int64_t c = ca; c < cb;) {
        const int64_t row = R[c];
        int64_t lo = 0, hi = ns; /* the target t: super[t] <= row < super[t + 1] */
        while (hi - lo > 1) {
            const int64_t mid = (lo + hi) / 2;
            if (super[mid] <= row) lo = mid; else hi = mid;
        }
        const int64_t t = lo, ntr = pi[t + 1] - pi[t];
        const int32_t *restrict tr = sidx + pi[t];
        int64_t ce = c;
        while (ce < cb && R[ce] < super[t + 1]) ce++;
        for (int64_t r = c, p = 0; r < m; r++) {
            while (p < ntr && tr[p] < R[r]) p++;
            if (p == ntr || tr[p] != R[r]) return -1;
            rel[r] = (int32_t)p;
        }
        double *restrict D = (U && tslot[t] >= 0) ? U + tslot[t] : Lx + px[t];
        for (int64_t cc = c; cc < ce; cc++) {
            double *restrict dc = D + (int64_t)(R[cc] - super[t]) * ntr;
            const double *restrict w = W + (cc - ca) * mw - ca;
            for (int64_t r = cc; r < m; r++) dc[rel[r]] -= w[r];
        }
        c = ce;
    }
    return 0;
}

/* One group of supernodes (list, in the factor's order; closed under descendants): assembled
 * (dt_super_assemble), then each factored (dt_super_panel) and its whole update subtracted
 * (dt_super_update; the top set's blocks, tslot >= 0, receive theirs in U). Returns 0, 1 + the
 * column of a pivot that is not positive, or -1 (a row not found). */
int64_t dt_super_factor(const int32_t *super, const int32_t *pi, const int32_t *px, const int32_t *sidx,
                        double *Lx, int64_t ns, const int32_t *list, int64_t nl, const int64_t *aptr,
                        const int64_t *src, const int64_t *dest, const double *ax, const int64_t *tslot,
                        double *U, double *W, int32_t *rel, const void *const *blas)
{
    dt_super_assemble(super, pi, px, Lx, list, nl, aptr, src, dest, ax, tslot, 0, 0);
    for (int64_t q = 0; q < nl; q++) {
        const int64_t s = list[q];
        int64_t r = dt_super_panel(super, pi, px, Lx, s, blas);
        if (r) return r;
        const int64_t m = (pi[s + 1] - pi[s]) - (super[s + 1] - super[s]);
        r = dt_super_update(super, pi, px, sidx, Lx, ns, s, 0, m, tslot, U, W, rel, blas);
        if (r) return r;
    }
    return 0;
}

/* out[t, v, c] = y + shift[comp[v], c*T + t] for out (T, n, 3) and vertices with comp[v] >= 0 (the
 * others are left as they are), y the solution Y[vrow[v], c*T + t] where vrow[v] >= 0, else the
 * constrained position P[prow[v], c*T + t] where prow[v] >= 0, else 0. Returns 0 if an entry written
 * is not finite, else 1. */
int dt_finish(const double *Y, const int64_t *vrow, const double *P, const int64_t *prow,
              const int64_t *comp, const double *shift, double *out, int64_t T, int64_t n)
{
    const int64_t k = 3 * T;
    int ok = 1;
    for (int64_t v = 0; v < n; v++) {
        const int64_t g = comp[v];
        if (g < 0) continue;
        const double *s = shift + g * k;
        const double *y = vrow[v] >= 0 ? Y + vrow[v] * k : (prow[v] >= 0 ? P + prow[v] * k : 0);
        for (int64_t c = 0; c < 3; c++)
            for (int64_t t = 0; t < T; t++) {
                const double val = (y ? y[c * T + t] : 0.0) + s[c * T + t];
                ok &= isfinite(val) ? 1 : 0;
                out[(t * n + v) * 3 + c] = val;
            }
    }
    return ok;
}

/* Inverses of the rest frames [v2 - v1, v3 - v1, v4 - v1] (edge vectors as columns) of faces F (m, 3)
 * of V (n, 3) into out (m, 3, 3), the identity's inverse where degenerate[f] != 0; the operations of
 * geometry.inverse_frames in the same order: the fourth-vertex offset c / sqrt(sqrt(|c|^2)), then the
 * adjugate, rows (c1 x c2, c2 x c0, c0 x c1) / det with det = c0 . (c1 x c2). Returns how many
 * non-degenerate faces with c != 0 have |c|^2 outside [2^-900, 2^900] or not finite (the caller then
 * redoes those with numpy). */
int64_t dt_inverse_frames(const double *V, const int64_t *F, int64_t m, const uint8_t *degenerate,
                          double *out)
{
    int64_t bad = 0;
    for (int64_t f = 0; f < m; f++) {
        double M[3][3]; /* M[row][column] */
        if (degenerate[f]) {
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++) M[i][j] = i == j ? 1.0 : 0.0;
        } else {
            const double *a = V + 3 * F[3 * f], *b = V + 3 * F[3 * f + 1], *d = V + 3 * F[3 * f + 2];
            const double x1 = b[0] - a[0], y1 = b[1] - a[1], z1 = b[2] - a[2];
            const double x2 = d[0] - a[0], y2 = d[1] - a[1], z2 = d[2] - a[2];
            const double cx = y1 * z2 - z1 * y2;
            const double cy = z1 * x2 - x1 * z2;
            const double cz = x1 * y2 - y1 * x2;
            const double n2 = (cx * cx + cz * cz) + cy * cy; /* numpy's einsum order over 3 values */
            if (!(n2 >= TINY && n2 <= HUGE_N2) && !(cx == 0.0 && cy == 0.0 && cz == 0.0)) bad++;
            const double root = sqrt(n2);
            const double s = root > 0 ? 1.0 / sqrt(root) : 0.0;
            M[0][0] = x1; M[1][0] = y1; M[2][0] = z1;
            M[0][1] = x2; M[1][1] = y2; M[2][1] = z2;
            M[0][2] = cx * s; M[1][2] = cy * s; M[2][2] = cz * s;
        }
        const double c0[3] = {M[0][0], M[1][0], M[2][0]};
        const double c1[3] = {M[0][1], M[1][1], M[2][1]};
        const double c2[3] = {M[0][2], M[1][2], M[2][2]};
        const double r[3][3] = {
            {c1[1] * c2[2] - c1[2] * c2[1], c1[2] * c2[0] - c1[0] * c2[2], c1[0] * c2[1] - c1[1] * c2[0]},
            {c2[1] * c0[2] - c2[2] * c0[1], c2[2] * c0[0] - c2[0] * c0[2], c2[0] * c0[1] - c2[1] * c0[0]},
            {c0[1] * c1[2] - c0[2] * c1[1], c0[2] * c1[0] - c0[0] * c1[2], c0[0] * c1[1] - c0[1] * c1[0]},
        };
        const double det = c0[0] * r[0][0] + c0[1] * r[0][1] + c0[2] * r[0][2];
        double *o = out + 9 * f;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) o[3 * i + j] = r[i][j] / det;
    }
    return bad;
}

/* degenerate[f] = !(|e1 x e2| > tol * max(|e1|^2, |e2|^2, |e3|^2)) for faces F (m, 3) of V (n, 3),
 * e3 = e2 - e1: geometry.degenerate_faces in the same operations (its einsum sums three squares as
 * (x^2 + z^2) + y^2, its norm as (x^2 + y^2) + z^2). */
void dt_degenerate_faces(const double *V, const int64_t *F, int64_t m, double tol, uint8_t *degenerate)
{
    for (int64_t f = 0; f < m; f++) {
        const double *a = V + 3 * F[3 * f], *b = V + 3 * F[3 * f + 1], *d = V + 3 * F[3 * f + 2];
        const double x1 = b[0] - a[0], y1 = b[1] - a[1], z1 = b[2] - a[2];
        const double x2 = d[0] - a[0], y2 = d[1] - a[1], z2 = d[2] - a[2];
        const double x3 = x2 - x1, y3 = y2 - y1, z3 = z2 - z1;
        const double l1 = (x1 * x1 + z1 * z1) + y1 * y1;
        const double l2 = (x2 * x2 + z2 * z2) + y2 * y2;
        const double l3 = (x3 * x3 + z3 * z3) + y3 * y3;
        double longest = l1;
        if (l2 > longest || l2 != l2) longest = l2;
        if (l3 > longest || l3 != l3) longest = l3;
        if (l1 != l1) longest = l1;
        const double cx = y1 * z2 - z1 * y2;
        const double cy = z1 * x2 - x1 * z2;
        const double cz = x1 * y2 - y1 * x2;
        const double da = sqrt((cx * cx + cy * cy) + cz * cz);
        degenerate[f] = !(da > tol * longest);
    }
}

/* ---- Closest points on a triangle mesh: a bounding-volume hierarchy (median splits) queried with a
 * starting face per point. ---------------------------------------------------------------------- */

/* Closest point out of p on the segment [a, b]; returns its squared distance. The segment is taken
 * from its lexicographically smaller end, so that the two faces sharing an edge give the same bits
 * for it (an exact tie, which the search then breaks the same way whatever the round-off of p). */
static double closest_on_segment(const double *p, const double *a, const double *b, double *out)
{
    if (b[0] < a[0] || (b[0] == a[0] && (b[1] < a[1] || (b[1] == a[1] && b[2] < a[2])))) {
        const double *t = a;
        a = b;
        b = t;
    }
    const double e[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    const double ee = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
    double t = ee > 0 ? ((p[0] - a[0]) * e[0] + (p[1] - a[1]) * e[1] + (p[2] - a[2]) * e[2]) / ee : 0.0;
    t = t < 0 ? 0 : (t > 1 ? 1 : t);
    double d2 = 0;
    for (int i = 0; i < 3; i++) {
        out[i] = a[i] + t * e[i];
        d2 += (p[i] - out[i]) * (p[i] - out[i]);
    }
    return d2;
}

/* Closest point out of p on the triangle (a, b, c) by Voronoi regions (Ericson, Real-Time Collision
 * Detection, 5.1.5), a point on an edge by closest_on_segment (the same bits from either face of the
 * edge); returns its squared distance. A triangle without area (no interior region applies) takes
 * the closest of its three edges. */
static double closest_on_triangle(const double *p, const double *a, const double *b, const double *c,
                                  double *out)
{
    double ab[3], ac[3], ap[3], bp[3], cp[3];
    for (int i = 0; i < 3; i++) {
        ab[i] = b[i] - a[i];
        ac[i] = c[i] - a[i];
        ap[i] = p[i] - a[i];
        bp[i] = p[i] - b[i];
        cp[i] = p[i] - c[i];
    }
    const double d1 = ab[0] * ap[0] + ab[1] * ap[1] + ab[2] * ap[2];
    const double d2 = ac[0] * ap[0] + ac[1] * ap[1] + ac[2] * ap[2];
    const double d3 = ab[0] * bp[0] + ab[1] * bp[1] + ab[2] * bp[2];
    const double d4 = ac[0] * bp[0] + ac[1] * bp[1] + ac[2] * bp[2];
    const double d5 = ab[0] * cp[0] + ab[1] * cp[1] + ab[2] * cp[2];
    const double d6 = ac[0] * cp[0] + ac[1] * cp[1] + ac[2] * cp[2];
    const double va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;
    const double *q = 0; /* a vertex, or null */
    double s = 0, t = 0; /* otherwise out = a + s ab + t ac */
    if (d1 <= 0 && d2 <= 0) q = a;
    else if (d3 >= 0 && d4 <= d3) q = b;
    else if (d6 >= 0 && d5 <= d6) q = c;
    else if (vc <= 0 && d1 >= 0 && d3 <= 0 && d1 - d3 > 0) return closest_on_segment(p, a, b, out);
    else if (vb <= 0 && d2 >= 0 && d6 <= 0 && d2 - d6 > 0) return closest_on_segment(p, a, c, out);
    else if (va <= 0 && d4 - d3 >= 0 && d5 - d6 >= 0 && (d4 - d3) + (d5 - d6) > 0)
        return closest_on_segment(p, b, c, out);
    else if (va + vb + vc > 0) {
        s = vb / (va + vb + vc);
        t = vc / (va + vb + vc);
    } else { /* no area: the closest of the edges */
        double o1[3], o2[3];
        double best = closest_on_segment(p, a, b, out);
        double e = closest_on_segment(p, b, c, o1);
        if (e < best) { best = e; out[0] = o1[0]; out[1] = o1[1]; out[2] = o1[2]; }
        e = closest_on_segment(p, c, a, o2);
        if (e < best) { best = e; out[0] = o2[0]; out[1] = o2[1]; out[2] = o2[2]; }
        return best;
    }
    double d = 0;
    for (int i = 0; i < 3; i++) {
        out[i] = q ? q[i] : a[i] + s * ab[i] + t * ac[i];
        d += (p[i] - out[i]) * (p[i] - out[i]);
    }
    return d;
}

/* Reorders idx[s..e) so that idx[mid] has the mid-th smallest key[idx[.] * 3] (the others on their
 * sides), by quickselect with the median of three as pivot. */
static void select_by_key(int64_t *idx, int64_t s, int64_t e, int64_t mid, const double *key)
{
    int64_t lo = s, hi = e - 1;
    while (hi > lo) {
        const int64_t m = lo + (hi - lo) / 2;
        double x = key[3 * idx[lo]], y = key[3 * idx[m]], z = key[3 * idx[hi]];
        const double pivot = x < y ? (y < z ? y : (x < z ? z : x)) : (x < z ? x : (y < z ? z : y));
        int64_t i = lo, j = hi;
        while (i <= j) {
            while (key[3 * idx[i]] < pivot) i++;
            while (key[3 * idx[j]] > pivot) j--;
            if (i <= j) {
                const int64_t tmp = idx[i];
                idx[i] = idx[j];
                idx[j] = tmp;
                i++;
                j--;
            }
        }
        if (mid <= j) hi = j;
        else if (mid >= i) lo = i;
        else return;
    }
}

/* One inner node of the hierarchy in a cache line: its two children's boxes (single precision,
 * rounded outwards, so that the distance to a box never exceeds the distance to what it holds), and
 * for each child either its node (cnt 0) or the leaf faces [-1 - kid, -1 - kid + cnt) of the
 * leaf-ordered corner array (cnt >= 1; cnt 0 with kid -1 for the empty child of a one-leaf tree). */
typedef struct {
    float lo[2][3], hi[2][3];
    int32_t kid[2], cnt[2];
} bvh_node_t;

typedef struct {
    const double *V;
    const int64_t *F;
    const double *cen; /* (m, 3) face centroids */
    int64_t *idx;      /* faces in leaf order */
    bvh_node_t *node;
    int64_t nodes, leaf;
} bvh_build_t;

static float float_down(double x)
{
    float f = (float)x;
    return (double)f > x ? nextafterf(f, -INFINITY) : f;
}

static float float_up(double x)
{
    float f = (float)x;
    return (double)f < x ? nextafterf(f, INFINITY) : f;
}

/* The box lo, hi of the corners of the faces idx[s..e). */
static void faces_box(const bvh_build_t *b, int64_t s, int64_t e, double *lo, double *hi)
{
    for (int i = 0; i < 3; i++) {
        lo[i] = INFINITY;
        hi[i] = -INFINITY;
    }
    for (int64_t q = s; q < e; q++)
        for (int c = 0; c < 3; c++) {
            const double *v = b->V + 3 * b->F[3 * b->idx[q] + c];
            for (int i = 0; i < 3; i++) {
                if (v[i] < lo[i]) lo[i] = v[i];
                if (v[i] > hi[i]) hi[i] = v[i];
            }
        }
}

/* Splits idx[s..e) (more than one face) at the median centroid along the centroids' longest extent;
 * returns the split. */
static int64_t split(bvh_build_t *b, int64_t s, int64_t e)
{
    double clo[3] = {INFINITY, INFINITY, INFINITY}, chi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int64_t q = s; q < e; q++)
        for (int i = 0; i < 3; i++) {
            const double x = b->cen[3 * b->idx[q] + i];
            if (x < clo[i]) clo[i] = x;
            if (x > chi[i]) chi[i] = x;
        }
    int axis = 0;
    for (int i = 1; i < 3; i++)
        if (chi[i] - clo[i] > chi[axis] - clo[axis]) axis = i;
    const int64_t mid = s + (e - s) / 2;
    select_by_key(b->idx, s, e, mid, b->cen + axis);
    return mid;
}

/* Child c of node n: its subtree's node kid (cnt 0) or the leaf faces from -1 - kid (cnt of them),
 * its box lo, hi rounded outwards to single precision. */
static void set_child(bvh_node_t *n, int c, int32_t kid, int32_t cnt, const double *lo, const double *hi)
{
    n->kid[c] = kid;
    n->cnt[c] = cnt;
    for (int i = 0; i < 3; i++) {
        n->lo[c][i] = float_down(lo[i]);
        n->hi[c][i] = float_up(hi[i]);
    }
}

/* Writes the inner node of the faces idx[s..e) (more than `leaf` of them) and its subtree; returns
 * its number and the box of its faces in lo, hi. */
static int32_t build_node(bvh_build_t *b, int64_t s, int64_t e, double *lo, double *hi)
{
    const int32_t n = (int32_t)b->nodes++;
    const int64_t mid = split(b, s, e);
    const int64_t r[3] = {s, mid, e};
    for (int c = 0; c < 2; c++) {
        double clo[3], chi[3];
        if (r[c + 1] - r[c] <= b->leaf) {
            faces_box(b, r[c], r[c + 1], clo, chi);
            set_child(&b->node[n], c, (int32_t)(-1 - r[c]), (int32_t)(r[c + 1] - r[c]), clo, chi);
        } else {
            set_child(&b->node[n], c, build_node(b, r[c], r[c + 1], clo, chi), 0, clo, chi);
        }
        for (int i = 0; i < 3; i++) {
            if (c == 0 || clo[i] < lo[i]) lo[i] = clo[i];
            if (c == 0 || chi[i] > hi[i]) hi[i] = chi[i];
        }
    }
    return n;
}

/* Builds the hierarchy of the faces F (m, 3) of V (n, 3), 1 <= m < 2^31: inner nodes (at most m) into
 * node, 64 bytes each, node 0 the root; splits at the median centroid along the centroids' longest
 * extent down to at most `leaf` faces; idx (m,) receives the faces in leaf order, tri (m, 9) their
 * corners and lcen (m, 3) their centroids ((v1 + v2 + v3) / 3). Returns the number of inner nodes,
 * or -1 if the work array cannot be allocated. */
int64_t dt_bvh_build(const double *V, const int64_t *F, int64_t m, int64_t leaf, int64_t *idx, void *node,
                     double *tri, double *lcen)
{
    double *cen = malloc((size_t)(3 * m) * sizeof(double));
    if (!cen) return -1;
    for (int64_t f = 0; f < m; f++) {
        idx[f] = f;
        for (int i = 0; i < 3; i++)
            cen[3 * f + i] = (V[3 * F[3 * f] + i] + V[3 * F[3 * f + 1] + i] + V[3 * F[3 * f + 2] + i]) / 3.0;
    }
    bvh_build_t b = {V, F, cen, idx, (bvh_node_t *)node, 0, leaf < 1 ? 1 : leaf};
    double lo[3], hi[3];
    if (m <= b.leaf) { /* one leaf: the root's first child, the second empty */
        const double empty_lo[3] = {INFINITY, INFINITY, INFINITY};
        const double empty_hi[3] = {-INFINITY, -INFINITY, -INFINITY};
        faces_box(&b, 0, m, lo, hi);
        set_child(b.node, 0, -1, (int32_t)m, lo, hi);
        set_child(b.node, 1, -1, 0, empty_lo, empty_hi);
        b.nodes = 1;
    } else {
        build_node(&b, 0, m, lo, hi);
    }
    for (int64_t q = 0; q < m; q++) {
        for (int c = 0; c < 3; c++)
            for (int i = 0; i < 3; i++) tri[9 * q + 3 * c + i] = V[3 * F[3 * idx[q] + c] + i];
        for (int i = 0; i < 3; i++) lcen[3 * q + i] = cen[3 * idx[q] + i];
    }
    free(cen);
    return b.nodes;
}

/* Squared distance from p to child c's box of node n (0 inside; +inf for an empty box). */
static inline double box_distance2(const bvh_node_t *n, int c, const double *p)
{
    double d = 0;
    for (int i = 0; i < 3; i++) {
        const double g = fmax(fmax((double)n->lo[c][i] - p[i], p[i] - (double)n->hi[c][i]), 0.0);
        d += g * g;
    }
    return d;
}

typedef struct {
    int32_t kid, cnt;
    double d2;
} bvh_entry_t;

/* The closest point c on the hierarchy's mesh to p (finite), its face (returned) and squared
 * distance *d2; of equally near faces (an edge or a corner they share) the lowest-numbered. The
 * search starts from face h of (V, F) if h >= 0; the answer does not depend on it. */
static int64_t closest_one(const bvh_node_t *nodes, const int64_t *idx, const double *tri, const double *V,
                           const int64_t *F, const double *p, int64_t h, double *d2, double *bc)
{
    bvh_entry_t stack[256]; /* a balanced tree: depth below 64, at most depth + 1 entries */
    double best = INFINITY, c[3];
    int64_t bf = -1;
    bc[0] = bc[1] = bc[2] = NAN;
    if (h >= 0) {
        const int64_t *t = F + 3 * h;
        best = closest_on_triangle(p, V + 3 * t[0], V + 3 * t[1], V + 3 * t[2], bc);
        bf = h;
    }
    int top = 0;
    stack[top++] = (bvh_entry_t){0, 0, 0.0};
    while (top) {
        const bvh_entry_t e = stack[--top];
        if (e.d2 > best) continue; /* a box at the same distance may hold a tie with a lower number */
        if (e.cnt) {
            for (int64_t q = -1 - (int64_t)e.kid, end = q + e.cnt; q < end; q++) {
                const double *t = tri + 9 * q;
                const double d = closest_on_triangle(p, t, t + 3, t + 6, c);
                if (d < best || (d == best && idx[q] < bf)) {
                    best = d;
                    bf = idx[q];
                    bc[0] = c[0], bc[1] = c[1], bc[2] = c[2];
                }
            }
            continue;
        }
        const bvh_node_t *n = nodes + e.kid;
        const double d0 = box_distance2(n, 0, p), d1 = box_distance2(n, 1, p);
        const int near = d1 < d0; /* the nearer child is searched first (pushed last) */
        const double dn = near ? d1 : d0, df = near ? d0 : d1;
        if (df <= best && df < INFINITY) stack[top++] = (bvh_entry_t){n->kid[!near], n->cnt[!near], df};
        if (dn <= best && dn < INFINITY) stack[top++] = (bvh_entry_t){n->kid[near], n->cnt[near], dn};
    }
    *d2 = best;
    return bf;
}

static inline int finite3(const double *p) { return isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]); }

/* For the points P of the blocks first, first + step, ... (each `block` rows of P's k): the squared
 * distance d2, the face (the lowest-numbered of equally near ones) and the closest point C on the
 * mesh of the hierarchy (node, idx, tri of dt_bvh_build). The search starts from the distance to
 * face hint[i] of (V, F) when hint is given and hint[i] >= 0 (any face gives the same answer; a near
 * one prunes most of the tree). A point with a coordinate that is not finite gets d2 = NaN, face -1
 * and C = NaN. */
void dt_bvh_closest(const void *node, const int64_t *idx, const double *tri, const double *V,
                    const int64_t *F, const int64_t *hint, const double *P, int64_t k, int64_t first,
                    int64_t step, int64_t block, double *d2, int64_t *face, double *C)
{
    for (int64_t b0 = first * block; b0 < k; b0 += step * block) {
        const int64_t b1 = b0 + block < k ? b0 + block : k;
        for (int64_t i = b0; i < b1; i++) {
            if (!finite3(P + 3 * i)) {
                d2[i] = NAN;
                face[i] = -1;
                C[3 * i] = C[3 * i + 1] = C[3 * i + 2] = NAN;
                continue;
            }
            face[i] = closest_one((const bvh_node_t *)node, idx, tri, V, F, P + 3 * i, hint ? hint[i] : -1,
                                  d2 + i, C + 3 * i);
        }
    }
}

/* The k faces with the nearest centroids to p (cen: centroids in leaf order) by the hierarchy (a
 * face's box holds its centroid, so a box's distance bounds its centroids'), nearest first, ties in
 * the order found, into kf (face numbers) with their squared distances kd; returns how many (k, or
 * fewer on a smaller mesh). */
static int64_t nearest_centroids(const bvh_node_t *nodes, const int64_t *idx, const double *cen,
                                 const double *p, int64_t k, double *kd, int64_t *kf)
{
    bvh_entry_t stack[256];
    int64_t cnt = 0;
    int top = 0;
    stack[top++] = (bvh_entry_t){0, 0, 0.0};
    while (top) {
        const bvh_entry_t e = stack[--top];
        if (cnt == k && e.d2 >= kd[k - 1]) continue;
        if (e.cnt) {
            for (int64_t q = -1 - (int64_t)e.kid, end = q + e.cnt; q < end; q++) {
                const double *c = cen + 3 * q;
                const double d = (c[0] - p[0]) * (c[0] - p[0]) + (c[1] - p[1]) * (c[1] - p[1]) +
                                 (c[2] - p[2]) * (c[2] - p[2]);
                if (cnt == k && !(d < kd[k - 1])) continue;
                int64_t j = cnt < k ? cnt++ : k - 1;
                while (j > 0 && d < kd[j - 1]) {
                    kd[j] = kd[j - 1];
                    kf[j] = kf[j - 1];
                    j--;
                }
                kd[j] = d;
                kf[j] = idx[q];
            }
            continue;
        }
        const bvh_node_t *n = nodes + e.kid;
        const double d0 = box_distance2(n, 0, p), d1 = box_distance2(n, 1, p);
        const int near = d1 < d0;
        const double dn = near ? d1 : d0, df = near ? d0 : d1;
        const double bound = cnt == k ? kd[k - 1] : INFINITY;
        if (df < bound) stack[top++] = (bvh_entry_t){n->kid[!near], n->cnt[!near], df};
        if (dn < bound) stack[top++] = (bvh_entry_t){n->kid[near], n->cnt[near], dn};
    }
    return cnt;
}

/* The closest point on the faces cand[0..nc) whose normal fn passes n . fn > 0, scanned in order (a
 * later face replaces the one found only if strictly nearer); returns the face or -1, its point in c. */
static int64_t closest_valid_among(const double *p, const double *n, const double *V, const int64_t *F,
                                   const double *fn, const int64_t *cand, int64_t nc, double *c)
{
    double best = INFINITY, o[3];
    int64_t bf = -1;
    for (int64_t j = 0; j < nc; j++) {
        const int64_t f = cand[j];
        const double *u = fn + 3 * f;
        if (!(u[0] * n[0] + u[1] * n[1] + u[2] * n[2] > 0)) continue;
        const int64_t *t = F + 3 * f;
        const double d = closest_on_triangle(p, V + 3 * t[0], V + 3 * t[1], V + 3 * t[2], o);
        if (d < best) {
            best = d;
            bf = f;
            c[0] = o[0], c[1] = o[1], c[2] = o[2];
        }
    }
    return bf;
}

/* Closest valid points (correspondence.closest_valid_points): for the points P (k, 3) with unit
 * normals N of the blocks first, first + step, ... (`block` rows each), the closest point of the
 * mesh (V, F) of the hierarchy (started from face hint[i] when hint is given and hint[i] >= 0) into
 * I (its face) and C; it is valid when the face's unit normal fn (m, 3) has fn . n > 0. Otherwise the
 * closest point on a face that passes is looked for among the faces around the closest one's corners
 * (inc_ptr, inc_idx: the vertex-face incidence in CSR, at most `cap` faces per corner, padded with
 * the face itself) followed by the `k0` faces with the nearest centroids, then among the `k1`
 * nearest (k1 > k0; none if k1 <= 0). face[i] is the valid face or -1, valid[i] 1 or 0; C holds the
 * valid point, else the closest one. cen: the centroids in the tree's leaf order. Returns -1 if the
 * candidate buffers cannot be allocated, else 0. */
int dt_closest_valid(const void *node, const int64_t *idx, const double *tri, const double *cen,
                     const double *V, const int64_t *F, const double *fn, const int64_t *inc_ptr,
                     const int64_t *inc_idx, const int64_t *hint, const double *P, const double *N,
                     int64_t k, int64_t k0, int64_t k1, int64_t cap, int64_t first, int64_t step,
                     int64_t block, int64_t *I, double *C, int64_t *face, uint8_t *valid)
{
    const bvh_node_t *nodes = (const bvh_node_t *)node;
    const int64_t kmax = (k1 > k0 ? k1 : k0) + 3 * cap;
    int64_t *cand = malloc((size_t)(kmax > 0 ? kmax : 1) * sizeof(int64_t));
    double *kd = malloc((size_t)(kmax > 0 ? kmax : 1) * sizeof(double));
    if (!cand || !kd) {
        free(cand);
        free(kd);
        return -1;
    }
    for (int64_t b0 = first * block; b0 < k; b0 += step * block) {
        const int64_t b1 = b0 + block < k ? b0 + block : k;
        for (int64_t i = b0; i < b1; i++) {
            const double *p = P + 3 * i, *n = N + 3 * i;
            double *c = C + 3 * i, d2;
            face[i] = -1;
            valid[i] = 0;
            if (!finite3(p)) {
                I[i] = -1;
                c[0] = c[1] = c[2] = NAN;
                continue;
            }
            const int64_t f = closest_one(nodes, idx, tri, V, F, p, hint ? hint[i] : -1, &d2, c);
            I[i] = f;
            const double *u = fn + 3 * f;
            if (u[0] * n[0] + u[1] * n[1] + u[2] * n[2] > 0) {
                face[i] = f;
                valid[i] = 1;
                continue;
            }
            /* the faces around the closest one's corners, then the k0 nearest by centroid */
            int64_t nc = 0;
            for (int j = 0; j < 3; j++) {
                const int64_t v = F[3 * f + j], s0 = inc_ptr[v], cnt = inc_ptr[v + 1] - s0;
                for (int64_t q = 0; q < cap; q++) cand[nc++] = q < cnt ? inc_idx[s0 + q] : f;
            }
            for (int stage = 0; stage < 2; stage++) {
                const int64_t kk = stage ? k1 : k0;
                if (kk <= 0 || (stage && k1 <= k0)) break;
                if (stage) nc = 0; /* the k1 nearest alone */
                nc += nearest_centroids(nodes, idx, cen, p, kk, kd, cand + nc);
                double o[3] = {0, 0, 0};
                const int64_t g = closest_valid_among(p, n, V, F, fn, cand, nc, o);
                if (g >= 0) {
                    face[i] = g;
                    valid[i] = 1;
                    c[0] = o[0], c[1] = o[1], c[2] = o[2];
                    break;
                }
            }
        }
    }
    free(cand);
    free(kd);
    return 0;
}
