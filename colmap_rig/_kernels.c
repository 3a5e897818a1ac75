/* The compiled loops of colmap-rig (C99 + OpenMP), called through ctypes by colmap_rig/compiled.py.
 *
 * Built by `pip install` (setup.py) or, in a source checkout, on first use by compiled.py. Every
 * array is C-contiguous float64 (double) or int64; shapes are in the Python wrappers' docstrings
 * (problem/chain.py, problem/projection.py, solve/kernels.py, stats/network.py), whose numpy
 * references the tests hold these loops equal to. `threads` is the number of OpenMP threads of a
 * loop; a loop on one thread opens no parallel region.
 */

#include <stdint.h>
#include <math.h>
#include <stdlib.h>

typedef int64_t i64;

/* ---- pose composition (problem/chain.py) ------------------------------------------------------ */

void points_in_cam(const double *R_f, const double *t_f, const double *R_s, const double *t_s, const double *X,
                   const i64 *obs_frame, const i64 *obs_sensor, const i64 *obs_point, i64 M, double *out, int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 m = 0; m < M; ++m) {
        const double *R = R_f + 9 * obs_frame[m], *t = t_f + 3 * obs_frame[m];
        const double *S = R_s + 9 * obs_sensor[m], *u = t_s + 3 * obs_sensor[m];
        const double *x = X + 3 * obs_point[m];
        double q[3];
        for (int i = 0; i < 3; ++i)
            q[i] = R[3 * i] * x[0] + R[3 * i + 1] * x[1] + R[3 * i + 2] * x[2] + t[i];
        for (int i = 0; i < 3; ++i)
            out[3 * m + i] = S[3 * i] * q[0] + S[3 * i + 1] * q[1] + S[3 * i + 2] * q[2] + u[i];
    }
}

void chain_jacobians(const double *R_f, const double *t_f, const double *R_s, const double *X, const i64 *obs_frame,
                     const i64 *obs_sensor, const i64 *obs_point, i64 M, const double *J, double *J_frame,
                     double *J_sensor, double *J_point, int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 m = 0; m < M; ++m) {
        const double *R = R_f + 9 * obs_frame[m], *t = t_f + 3 * obs_frame[m];
        const double *S = R_s + 9 * obs_sensor[m];
        const double *x = X + 3 * obs_point[m];
        double a[3], q[3], c[3];
        for (int i = 0; i < 3; ++i) {
            a[i] = R[3 * i] * x[0] + R[3 * i + 1] * x[1] + R[3 * i + 2] * x[2];      /* a = R_f X */
            q[i] = a[i] + t[i];
        }
        for (int i = 0; i < 3; ++i)
            c[i] = S[3 * i] * q[0] + S[3 * i + 1] * q[1] + S[3 * i + 2] * q[2];      /* R_s q */
        for (int b = 0; b < 2; ++b) {
            const double *j = J + 6 * m + 3 * b;
            double *jf = J_frame + 12 * m + 6 * b, *js = J_sensor + 12 * m + 6 * b, *jp = J_point + 6 * m + 3 * b;
            double B[3];                                                              /* B_b = J_b R_s */
            for (int k = 0; k < 3; ++k)
                B[k] = j[0] * S[k] + j[1] * S[3 + k] + j[2] * S[6 + k];
            jf[0] = a[1] * B[2] - a[2] * B[1];
            jf[1] = a[2] * B[0] - a[0] * B[2];
            jf[2] = a[0] * B[1] - a[1] * B[0];
            jf[3] = B[0]; jf[4] = B[1]; jf[5] = B[2];
            js[0] = c[1] * j[2] - c[2] * j[1];
            js[1] = c[2] * j[0] - c[0] * j[2];
            js[2] = c[0] * j[1] - c[1] * j[0];
            js[3] = j[0]; js[4] = j[1]; js[5] = j[2];
            for (int k = 0; k < 3; ++k)
                jp[k] = B[0] * R[k] + B[1] * R[3 + k] + B[2] * R[6 + k];
        }
    }
}

/* ---- fused pinhole-family projection (problem/projection.py) ---------------------------------- */

void pinhole_family(const double *points_in_cam, const double *table, const i64 *camera, const i64 *rows, i64 N,
                    const double *observed, const double *inv_sigma, double *residual, double *J, int with_jacobian,
                    int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 i = 0; i < N; ++i) {
        const double *c = table + 6 * camera[i];
        const i64 m = rows[i];
        const double fx = c[0], fy = c[1], cx = c[2], cy = c[3], k1 = c[4], k2 = c[5];
        const double inv_z = 1.0 / points_in_cam[3 * m + 2];
        const double u = points_in_cam[3 * m] * inv_z, v = points_in_cam[3 * m + 1] * inv_z;
        const double r2 = u * u + v * v;
        const double scale = 1.0 + r2 * (k1 + k2 * r2);
        const double w = inv_sigma[m];
        residual[2 * m] = (fx * scale * u + cx - observed[2 * i]) * w;
        residual[2 * m + 1] = (fy * scale * v + cy - observed[2 * i + 1]) * w;
        if (with_jacobian) {
            const double g2 = 2.0 * (k1 + 2.0 * k2 * r2);        /* 2·∂radial/∂r² */
            const double d00 = fx * (scale + g2 * u * u) * w, d01 = fx * (g2 * u * v) * w;
            const double d10 = fy * (g2 * u * v) * w, d11 = fy * (scale + g2 * v * v) * w;
            double *Jm = J + 6 * m;
            Jm[0] = d00 * inv_z; Jm[1] = d01 * inv_z; Jm[2] = -(d00 * u + d01 * v) * inv_z;
            Jm[3] = d10 * inv_z; Jm[4] = d11 * inv_z; Jm[5] = -(d10 * u + d11 * v) * inv_z;
        }
    }
}

/* ---- Schur complement (solve/kernels.py) ------------------------------------------------------ */

void count_pairs(const i64 *point_major_instance, const i64 *point_ptr, i64 num_points, i64 *counts)
{
    for (i64 p = 0; p < num_points; ++p) {
        const i64 start = point_ptr[p], end = point_ptr[p + 1];
        for (i64 q = start; q < end; ++q)
            counts[point_major_instance[q] + 1] += end - q;
    }
}

void fill_pairs(const i64 *point_major_instance, const i64 *point_ptr, i64 num_points, i64 *fill, i64 *out)
{
    for (i64 p = 0; p < num_points; ++p) {
        const i64 start = point_ptr[p], end = point_ptr[p + 1];
        for (i64 q = start; q < end; ++q) {
            const i64 g = point_major_instance[q];
            for (i64 r = q; r < end; ++r)
                out[fill[g]++] = point_major_instance[r];
        }
    }
}

void coupling_blocks(const double *v_inv, const double *w_point_major, const i64 *point_major_offset,
                     const i64 *point_major_instance, const i64 *entry_point, const i64 *entry_position,
                     const i64 *instance_entry_ptr, const i64 *point_ptr, const i64 *instance_k, i64 num_instances,
                     const i64 *target_ptr, const i64 *target_col, const i64 *target_offset, i64 max_k,
                     double *out, int threads)
{
    /* instances dealt round-robin; a target block is written by its row instance's thread only */
    #pragma omp parallel num_threads(threads) if (threads > 1)
    {
        double *y = malloc(sizeof(double) * 3 * (size_t)(max_k > 0 ? max_k : 1));
        #pragma omp for schedule(static, 1)
        for (i64 g = 0; g < num_instances; ++g) {
            const i64 ka = instance_k[g];
            for (i64 e = instance_entry_ptr[g]; e < instance_entry_ptr[g + 1]; ++e) {
                const i64 p = entry_point[e], qa = entry_position[e];
                const double *wa = w_point_major + point_major_offset[qa];
                const double *vi = v_inv + 9 * p;
                for (i64 i = 0; i < ka; ++i)                   /* y = W_e V_p⁻¹ (ka × 3) */
                    for (int b = 0; b < 3; ++b)
                        y[3 * i + b] = wa[3 * i] * vi[b] + wa[3 * i + 1] * vi[3 + b] + wa[3 * i + 2] * vi[6 + b];
                i64 t = target_ptr[g];
                for (i64 q = qa; q < point_ptr[p + 1]; ++q) {
                    const i64 gb = point_major_instance[q];
                    while (target_col[t] != gb)                 /* both ascending in g': a merge, not a search */
                        ++t;
                    const i64 kb = instance_k[gb];
                    const double *wb = w_point_major + point_major_offset[q];
                    double *o = out + target_offset[t];
                    if (ka == 6 && kb == 6) {                   /* poses: the hot case, unrolled */
                        for (int i = 0; i < 6; ++i) {
                            const double y0 = y[3 * i], y1 = y[3 * i + 1], y2 = y[3 * i + 2];
                            for (int j = 0; j < 6; ++j)
                                o[6 * i + j] += y0 * wb[3 * j] + y1 * wb[3 * j + 1] + y2 * wb[3 * j + 2];
                        }
                        continue;
                    }
                    for (i64 i = 0; i < ka; ++i) {
                        const double y0 = y[3 * i], y1 = y[3 * i + 1], y2 = y[3 * i + 2];
                        for (i64 j = 0; j < kb; ++j)
                            o[i * kb + j] += y0 * wb[3 * j] + y1 * wb[3 * j + 1] + y2 * wb[3 * j + 2];
                    }
                }
            }
        }
        free(y);
    }
}

void point_blocks(const double *w, const double *r, const double *Jp, i64 num_types, const double *const *jacobians,
                  const i64 *jacobian_k, const i64 *obs_entry, i64 M, const i64 *point_obs_ptr, const i64 *point_obs,
                  i64 num_points, const i64 *point_major_offset, double *V, double *g_points, double *w_point_major,
                  int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 p = 0; p < num_points; ++p) {
        double *Vp = V + 9 * p, *gp = g_points + 3 * p;
        for (i64 s = point_obs_ptr[p]; s < point_obs_ptr[p + 1]; ++s) {
            const i64 m = point_obs[s];
            const double wm = w[m];
            const double *jp = Jp + 6 * m;
            for (int a = 0; a < 3; ++a) {
                const double u0 = wm * jp[a], u1 = wm * jp[3 + a];
                gp[a] += u0 * r[2 * m] + u1 * r[2 * m + 1];
                for (int b = 0; b < 3; ++b)
                    Vp[3 * a + b] += u0 * jp[b] + u1 * jp[3 + b];
            }
            for (i64 t = 0; t < num_types; ++t) {
                const i64 q = obs_entry[t * M + m];
                if (q < 0)
                    continue;
                const i64 k = jacobian_k[t];
                const double *J = jacobians[t] + 2 * k * m;
                double *o = w_point_major + point_major_offset[q];
                for (i64 i = 0; i < k; ++i) {
                    const double u0 = wm * J[i], u1 = wm * J[k + i];
                    for (int b = 0; b < 3; ++b)
                        o[3 * i + b] += u0 * jp[b] + u1 * jp[3 + b];
                }
            }
        }
    }
}

void column_gradient(const double *wr, i64 M, i64 num_types, const double *const *jacobians, const i64 *jacobian_k,
                     const i64 *obs_instance, const i64 *instance_columns, const i64 *instance_column_ptr,
                     double *out)
{
    for (i64 t = 0; t < num_types; ++t) {
        const i64 k = jacobian_k[t];
        for (i64 m = 0; m < M; ++m) {
            const i64 g = obs_instance[t * M + m];
            if (g < 0)
                continue;
            const i64 *columns = instance_columns + instance_column_ptr[g];
            const double *J = jacobians[t] + 2 * k * m;
            for (i64 i = 0; i < k; ++i)
                if (columns[i] >= 0)
                    out[columns[i]] += J[i] * wr[2 * m] + J[k + i] * wr[2 * m + 1];
        }
    }
}

void w_product(const double *w_point_major, const i64 *point_major_offset, const i64 *point_major_instance,
               const i64 *point_ptr, i64 num_points, const i64 *instance_columns, const i64 *instance_column_ptr,
               int transpose, double *by_point, double *by_column)
{
    for (i64 p = 0; p < num_points; ++p) {
        for (i64 q = point_ptr[p]; q < point_ptr[p + 1]; ++q) {
            const i64 g = point_major_instance[q];
            const double *W = w_point_major + point_major_offset[q];
            const i64 c0 = instance_column_ptr[g], k = instance_column_ptr[g + 1] - c0;
            for (i64 i = 0; i < k; ++i) {
                const i64 col = instance_columns[c0 + i];
                if (col < 0)
                    continue;
                for (int b = 0; b < 3; ++b) {
                    if (transpose)                               /* (Wᵀ x)_p += W_row · x_col */
                        by_point[3 * p + b] += W[3 * i + b] * by_column[col];
                    else                                         /* (W z)_col += W_row · z_p */
                        by_column[col] += W[3 * i + b] * by_point[3 * p + b];
                }
            }
        }
    }
}

void place_blocks(const double *blocks, const i64 *target_ptr, const i64 *target_col, const i64 *target_offset,
                  const i64 *target_triplet_offset, const i64 *instance_k, i64 num_instances,
                  const i64 *instance_columns, const i64 *instance_column_ptr, int dense, double *S, i64 n,
                  i64 *rows, i64 *cols, double *values, int threads)
{
    #pragma omp parallel for schedule(static, 1) num_threads(threads) if (threads > 1)
    for (i64 g = 0; g < num_instances; ++g) {
        const i64 ka = instance_k[g], ca = instance_column_ptr[g];
        for (i64 t = target_ptr[g]; t < target_ptr[g + 1]; ++t) {
            const i64 gb = target_col[t];
            const i64 kb = instance_k[gb], cb = instance_column_ptr[gb];
            const double *B = blocks + target_offset[t];
            i64 k = target_triplet_offset[t];
            for (i64 i = 0; i < ka; ++i) {
                const i64 r = instance_columns[ca + i];
                if (r < 0)
                    continue;
                for (i64 j = 0; j < kb; ++j) {
                    const i64 col = instance_columns[cb + j];
                    if (col < 0)
                        continue;
                    const double v = B[i * kb + j];
                    if (dense) {
                        S[r * n + col] -= v;
                        if (gb != g)          /* the mirror block, in a row band of g' > g: no other writer */
                            S[col * n + r] -= v;
                        continue;
                    }
                    rows[k] = r; cols[k] = col; values[k] = -v;
                    ++k;
                    if (gb != g) {
                        rows[k] = col; cols[k] = r; values[k] = -v;
                        ++k;
                    }
                }
            }
        }
    }
}

void gram_blocks(const double *J1, i64 k1, const double *J2, i64 k2, const double *w, const i64 *ptr,
                 i64 num_targets, const i64 *obs, double *out, int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 t = 0; t < num_targets; ++t) {
        double *o = out + k1 * k2 * t;
        for (i64 s = ptr[t]; s < ptr[t + 1]; ++s) {
            const i64 m = obs[s];
            const double wm = w[m];
            const double *a = J1 + 2 * k1 * m, *b = J2 + 2 * k2 * m;
            for (i64 i = 0; i < k1; ++i) {
                const double u0 = wm * a[i], u1 = wm * a[k1 + i];
                for (i64 j = 0; j < k2; ++j)
                    o[i * k2 + j] += u0 * b[j] + u1 * b[k2 + j];
            }
        }
    }
}

/* ---- sparse Cholesky of the reduced system (solve/cholesky.py) ------------------------------- */

/* LAPACK/BLAS through the function pointers of scipy.linalg.cython_lapack / cython_blas (LP64) */
typedef void (*potrf_fn)(char *, int *, double *, int *, int *);
typedef void (*trsm_fn)(char *, char *, char *, char *, int *, int *, double *, double *, int *, double *, int *);
typedef void (*syrk_fn)(char *, char *, int *, int *, double *, double *, int *, double *, double *, int *);
typedef void (*gemm_fn)(char *, char *, int *, int *, int *, double *, double *, int *, double *, int *, double *,
                        double *, int *);

/* Minimum (external) degree ordering of a graph of n weighted nodes (CSR adj_ptr/adj, symmetric,
 * self loops ignored) on an explicit elimination graph of n × ceil(n/64) bits: eliminating v joins
 * its neighbours into a clique; the next node is the one of least summed neighbour weight (ties: the
 * lowest index). order (n,) receives the elimination order, structure (n × ceil(n/64) words) each
 * node's neighbours when it was eliminated (its column structure in the Cholesky factor). Returns 0,
 * or -1 when the work space cannot be allocated. */
int minimum_degree(const i64 *adj_ptr, const i64 *adj, const i64 *weight, i64 n, i64 *order, uint64_t *structure)
{
    const i64 W = (n + 63) / 64;
    uint64_t *A = calloc((size_t)(n * W > 0 ? n * W : 1), sizeof(uint64_t));
    i64 *degree = malloc((size_t)(n > 0 ? n : 1) * sizeof(i64));
    char *done = calloc((size_t)(n > 0 ? n : 1), 1);
    if (!A || !degree || !done) {
        free(A); free(degree); free(done);
        return -1;
    }
    for (i64 v = 0; v < n; ++v)
        for (i64 k = adj_ptr[v]; k < adj_ptr[v + 1]; ++k)
            if (adj[k] != v)
                A[v * W + adj[k] / 64] |= (uint64_t)1 << (adj[k] % 64);
    for (i64 v = 0; v < n; ++v) {
        i64 d = 0;
        for (i64 k = 0; k < W; ++k)
            for (uint64_t x = A[v * W + k]; x; x &= x - 1)
                d += weight[k * 64 + __builtin_ctzll(x)];
        degree[v] = d;
    }
    for (i64 step = 0; step < n; ++step) {
        i64 v = -1;
        for (i64 u = 0; u < n; ++u)
            if (!done[u] && (v < 0 || degree[u] < degree[v]))
                v = u;
        order[step] = v;
        done[v] = 1;
        const uint64_t *row = A + v * W;
        for (i64 k = 0; k < W; ++k)
            structure[v * W + k] = row[k];
        for (i64 k = 0; k < W; ++k)
            for (uint64_t x = row[k]; x; x &= x - 1) {
                const i64 u = k * 64 + __builtin_ctzll(x);
                uint64_t *ru = A + u * W;
                for (i64 l = 0; l < W; ++l)
                    ru[l] |= row[l];
                ru[u / 64] &= ~((uint64_t)1 << (u % 64));
                ru[v / 64] &= ~((uint64_t)1 << (v % 64));
                i64 d = 0;
                for (i64 l = 0; l < W; ++l)
                    for (uint64_t y = ru[l]; y; y &= y - 1)
                        d += weight[l * 64 + __builtin_ctzll(y)];
                degree[u] = d;
            }
    }
    free(A); free(degree); free(done);
    return 0;
}

/* Multifrontal supernodal Cholesky P S Pᵀ = L Lᵀ. Supernode s (in a postorder of the supernodal
 * elimination tree) owns columns snode_col[s] .. snode_col[s+1]-1 (w of them) and the r rows
 * rows[row_ptr[s] ..] below them (sorted); its panel of L, (w + r) × w column-major, starts at
 * L + panel_offset[s]. S's entries values[src[k]] are added at L[dst[k]]; each supernode's update
 * matrix (r × r, lower triangle) waits on `stack` until its parent (supernode of its first row) adds
 * it in; `front` (≥ max r² doubles) holds the trailing block being formed, `map` (n) is work space.
 * Returns 0, or s + 1 for the first supernode whose pivot block is not positive definite. */
i64 supernodal_cholesky(i64 num_snodes, const i64 *snode_col, const i64 *row_ptr, const i64 *rows,
                        const i64 *parent, const i64 *panel_offset, const double *values, const i64 *src,
                        const i64 *dst, i64 num_entries, double *L, double *stack, double *front, i64 *map,
                        i64 *stack_snode, i64 *stack_offset, const void *potrf_ptr, const void *trsm_ptr,
                        const void *syrk_ptr)
{
    potrf_fn potrf = (potrf_fn)potrf_ptr;
    trsm_fn trsm = (trsm_fn)trsm_ptr;
    syrk_fn syrk = (syrk_fn)syrk_ptr;
    char lower = 'L', right = 'R', trans = 'T', notrans = 'N', nonunit = 'N';
    double one = 1.0, minus_one = -1.0;
    for (i64 k = 0; k < panel_offset[num_snodes]; ++k)
        L[k] = 0.0;
    for (i64 k = 0; k < num_entries; ++k)
        L[dst[k]] += values[src[k]];
    i64 top = 0, end = 0;
    for (i64 s = 0; s < num_snodes; ++s) {
        const i64 c0 = snode_col[s], w = snode_col[s + 1] - c0, r = row_ptr[s + 1] - row_ptr[s], m = w + r;
        const i64 *R = rows + row_ptr[s];
        double *P = L + panel_offset[s];
        for (i64 i = 0; i < w; ++i)
            map[c0 + i] = i;
        for (i64 i = 0; i < r; ++i)
            map[R[i]] = w + i;
        for (i64 j = 0; j < r; ++j)
            for (i64 i = j; i < r; ++i)
                front[i + j * r] = 0.0;
        while (top > 0 && parent[stack_snode[top - 1]] == s) {       /* the children's updates, extend-add */
            const i64 c = stack_snode[--top];
            const i64 rc = row_ptr[c + 1] - row_ptr[c];
            const i64 *Rc = rows + row_ptr[c];
            const double *U = stack + stack_offset[top];
            for (i64 j = 0; j < rc; ++j) {
                const i64 tj = map[Rc[j]];
                const double *u = U + j * rc;
                if (tj < w) {
                    double *p = P + tj * m;
                    for (i64 i = j; i < rc; ++i)
                        p[map[Rc[i]]] += u[i];
                } else {
                    double *f = front + (tj - w) * r - w;
                    for (i64 i = j; i < rc; ++i)
                        f[map[Rc[i]]] += u[i];
                }
            }
            end = stack_offset[top];
        }
        int wi = (int)w, ri = (int)r, mi = (int)m, info = 0;
        potrf(&lower, &wi, P, &mi, &info);
        if (info != 0)
            return s + 1;
        if (r == 0)
            continue;
        trsm(&right, &lower, &trans, &nonunit, &ri, &wi, &one, P, &mi, P + w, &mi);
        syrk(&lower, &notrans, &ri, &wi, &minus_one, P + w, &mi, &one, front, &ri);
        double *U = stack + end;
        for (i64 j = 0; j < r; ++j)
            for (i64 i = j; i < r; ++i)
                U[i + j * r] = front[i + j * r];
        stack_snode[top] = s;
        stack_offset[top++] = end;
        end += r * r;
    }
    return 0;
}

/* x (n × k, row-major) ← L⁻¹ x (forward) and/or L⁻ᵀ x (backward) with the factor of supernodal_cholesky,
 * a supernode's columns by trsm and its rows below by gemm through `work` (≥ k × max r doubles); x is
 * taken as the column-major k × n matrix Xᵀ, so the solves are from the right. */
void supernodal_solve(i64 num_snodes, const i64 *snode_col, const i64 *row_ptr, const i64 *rows,
                      const i64 *panel_offset, const double *L, double *x, i64 k, int forward, int backward,
                      double *work, const void *trsm_ptr, const void *gemm_ptr)
{
    trsm_fn trsm = (trsm_fn)trsm_ptr;
    gemm_fn gemm = (gemm_fn)gemm_ptr;
    char right = 'R', lower = 'L', trans = 'T', notrans = 'N', nonunit = 'N';
    double one = 1.0, minus_one = -1.0, zero = 0.0;
    int ki = (int)k;
    if (forward)
        for (i64 s = 0; s < num_snodes; ++s) {
            const i64 c0 = snode_col[s], w = snode_col[s + 1] - c0, r = row_ptr[s + 1] - row_ptr[s];
            const i64 *R = rows + row_ptr[s];
            const double *P = L + panel_offset[s];
            int wi = (int)w, ri = (int)r, mi = (int)(w + r);
            trsm(&right, &lower, &trans, &nonunit, &ki, &wi, &one, (double *)P, &mi, x + c0 * k, &ki);
            if (r == 0)
                continue;
            gemm(&notrans, &trans, &ki, &ri, &wi, &one, x + c0 * k, &ki, (double *)P + w, &mi, &zero, work, &ki);
            for (i64 i = 0; i < r; ++i) {
                double *xi = x + R[i] * k;
                const double *u = work + i * k;
                for (i64 c = 0; c < k; ++c)
                    xi[c] -= u[c];
            }
        }
    if (backward)
        for (i64 s = num_snodes - 1; s >= 0; --s) {
            const i64 c0 = snode_col[s], w = snode_col[s + 1] - c0, r = row_ptr[s + 1] - row_ptr[s];
            const i64 *R = rows + row_ptr[s];
            const double *P = L + panel_offset[s];
            int wi = (int)w, ri = (int)r, mi = (int)(w + r);
            if (r > 0) {
                for (i64 i = 0; i < r; ++i) {
                    const double *xi = x + R[i] * k;
                    double *u = work + i * k;
                    for (i64 c = 0; c < k; ++c)
                        u[c] = xi[c];
                }
                gemm(&notrans, &notrans, &ki, &wi, &ri, &minus_one, work, &ki, (double *)P + w, &mi, &one,
                     x + c0 * k, &ki);
            }
            trsm(&right, &lower, &notrans, &nonunit, &ki, &wi, &one, (double *)P, &mi, x + c0 * k, &ki);
        }
}

/* ---- network figures (stats/network.py) ------------------------------------------------------- */

void min_cosine(const double *rays, const i64 *starts, const i64 *counts, i64 num_points, double *out, int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 p = 0; p < num_points; ++p) {
        const i64 s = starts[p], k = counts[p];
        double best = 1.0;
        for (i64 a = s; a < s + k; ++a)
            for (i64 b = a + 1; b < s + k; ++b) {
                const double c = rays[3 * a] * rays[3 * b] + rays[3 * a + 1] * rays[3 * b + 1]
                                 + rays[3 * a + 2] * rays[3 * b + 2];
                if (c < best)
                    best = c;
            }
        out[p] = best;
    }
}

/* ---- ray casting of the renderer (simulate/raycast.py) ---------------------------------------- */

static void bilinear3(const float *grid, i64 h, i64 w, double gx, double gy, double out[3])
{
    gx = gx < 0.0 ? 0.0 : (gx > w - 1.000001 ? w - 1.000001 : gx);
    gy = gy < 0.0 ? 0.0 : (gy > h - 1.000001 ? h - 1.000001 : gy);
    const i64 i = (i64)gy, j = (i64)gx;
    const double fy = gy - i, fx = gx - j;
    const double w00 = (1 - fy) * (1 - fx), w01 = (1 - fy) * fx, w10 = fy * (1 - fx), w11 = fy * fx;
    const float *a = grid + 3 * (i * w + j), *b = grid + 3 * ((i + 1) * w + j);
    for (int c = 0; c < 3; ++c)
        out[c] = w00 * a[c] + w01 * a[3 + c] + w10 * b[c] + w11 * b[3 + c];
}

void cast_terrain(const double *origin, const float *direction, i64 n, const float *field, i64 h, i64 w,
                  const double *lo, const double *step_base, int iterations, float *t, int threads)
{
    const double step = step_base[0], base = step_base[1];
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 k = 0; k < n; ++k) {
        const double dx = direction[3 * k], dy = direction[3 * k + 1], dz = direction[3 * k + 2];
        t[k] = (float)INFINITY;
        if (dz >= -1e-9)
            continue;
        double tt = (base - origin[2]) / dz, z[3];
        for (int it = 0; it < iterations; ++it) {
            bilinear3(field, h, w, (origin[0] + tt * dx - lo[0]) / step, (origin[1] + tt * dy - lo[1]) / step, z);
            tt -= (origin[2] + tt * dz - z[0]) / (dz - z[1] * dx - z[2] * dy);
        }
        if (tt > 0)
            t[k] = (float)tt;
    }
}

void cast_boxes(const double *origin, const float *direction, i64 width, const double *box_lo, const double *box_hi,
                const i64 *box_ids, const i64 *rect, i64 num_boxes, float *t, i64 *box, i64 *axis)
{
    for (i64 q = 0; q < num_boxes; ++q) {
        const i64 b = box_ids[q];
        for (i64 r = rect[4 * q + 2]; r < rect[4 * q + 3]; ++r)
            for (i64 c = rect[4 * q]; c < rect[4 * q + 1]; ++c) {
                const i64 k = r * width + c;
                double t_near = -INFINITY, t_far = INFINITY;
                i64 ax = 0;
                for (int a = 0; a < 3; ++a) {
                    const double d = direction[3 * k + a];
                    const double l = box_lo[3 * b + a] - origin[a], u = box_hi[3 * b + a] - origin[a];
                    if (d == 0.0) {
                        if (l > 0.0 || u < 0.0)
                            t_near = INFINITY;
                        continue;
                    }
                    double t0 = l / d, t1 = u / d;
                    if (t0 > t1) {
                        const double s = t0; t0 = t1; t1 = s;
                    }
                    if (t0 > t_near) {
                        t_near = t0;
                        ax = a;
                    }
                    if (t1 < t_far)
                        t_far = t1;
                }
                if (t_near <= t_far && t_near > 0.0 && t_near < t[k]) {
                    t[k] = (float)t_near;
                    box[k] = b;
                    axis[k] = ax;
                }
            }
    }
}
