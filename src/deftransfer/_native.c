/* Compiled kernels of the transfer's per-pose work; see _native.py (which builds this file once per
 * machine and calls it through ctypes) for what each computes and the numpy path it replaces.
 *
 * Layouts: a batch of T poses is vertex-major, (n, 3, T), so that the (n, 3T) matrix of the sparse
 * products and of the back-substitution has column c*T + t for coordinate c of pose t. Every array
 * is C-ordered; the Python side checks shapes, types and contiguity before each call.
 *
 * Compiled with -ffp-contract=off: no fused multiply-adds, so that stack, spmm and finish give the
 * same bits as the numpy operations they replace (same operations, same order); only the
 * back-substitution, which replaces CHOLMOD's and agrees with it to round-off, fuses them, written
 * out as fma() (MSUB) so that every loop of it rounds alike however the compiler vectorises it.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define TINY 0x1p-900
#define HUGE_N2 0x1p900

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
 * each step on a whole row of k columns; one to four columns have loops of their own width. Returns
 * -1 if the work row cannot be allocated. */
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
    default: { SOLVE_SWEEPS(k) } break;
    }
    if (k > 4) free(tj);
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
