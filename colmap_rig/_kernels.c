/* The compiled loops of colmap-rig (C99 + OpenMP), called through ctypes by colmap_rig/compiled.py.
 *
 * Built by `pip install` (setup.py) or, in a source checkout, on first use by compiled.py. Every
 * array is C-contiguous float64 (double) or int64 (the renderer's pixels and textures also float32,
 * int8, uint8); shapes are in the Python wrappers' docstrings (problem/chain.py, problem/projection.py,
 * solve/kernels.py, stats/network.py, stats/schur_inverse.py, simulate/raycast.py), whose numpy
 * references the tests hold these loops equal to. `threads` is the number of OpenMP threads of a
 * loop; a loop on one thread opens no parallel region.
 */

#include <stdint.h>
#include <math.h>
#include <stdlib.h>
#include <omp.h>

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

/* The target blocks of every instance g (row): the distinct instances g' >= g it shares a point with,
   found through g's own entries with a marker per instance (mark (G,), -1 on entry); nothing per
   entry pair is stored. count_targets: counts[g + 1] = their number; returns the number of entry
   pairs summed into them. fill_targets: them, ascending, at cols[ptr[g]:ptr[g + 1]]. */
static int compare_i64(const void *a, const void *b)
{
    const i64 x = *(const i64 *)a, y = *(const i64 *)b;
    return (x > y) - (x < y);
}

i64 count_targets(const i64 *point_major_instance, const i64 *point_ptr, const i64 *entry_point,
                  const i64 *entry_position, const i64 *instance_entry_ptr, i64 num_instances, i64 *mark,
                  i64 *counts)
{
    i64 pairs = 0;
    for (i64 g = 0; g < num_instances; ++g)
        for (i64 e = instance_entry_ptr[g]; e < instance_entry_ptr[g + 1]; ++e) {
            const i64 end = point_ptr[entry_point[e] + 1];
            pairs += end - entry_position[e];
            for (i64 q = entry_position[e]; q < end; ++q) {
                const i64 partner = point_major_instance[q];
                if (mark[partner] != g) {
                    mark[partner] = g;
                    ++counts[g + 1];
                }
            }
        }
    return pairs;
}

void fill_targets(const i64 *point_major_instance, const i64 *point_ptr, const i64 *entry_point,
                  const i64 *entry_position, const i64 *instance_entry_ptr, i64 num_instances, i64 *mark,
                  const i64 *ptr, i64 *cols)
{
    for (i64 g = 0; g < num_instances; ++g) {
        i64 fill = ptr[g];
        for (i64 e = instance_entry_ptr[g]; e < instance_entry_ptr[g + 1]; ++e)
            for (i64 q = entry_position[e]; q < point_ptr[entry_point[e] + 1]; ++q) {
                const i64 partner = point_major_instance[q];
                if (mark[partner] != g) {
                    mark[partner] = g;
                    cols[fill++] = partner;
                }
            }
        qsort(cols + ptr[g], (size_t)(fill - ptr[g]), sizeof(i64), compare_i64);
    }
}

void coupling_blocks(const double *v_inv, const double *w_point_major, const i64 *point_major_offset,
                     const i64 *point_major_instance, const i64 *point_ptr, i64 num_points, const i64 *instance_k,
                     const i64 *target_ptr, const i64 *target_col, const i64 *target_offset, i64 max_k,
                     const double *g_points, const i64 *instance_columns, const i64 *instance_column_ptr,
                     double *out, double *w_v_inv_g, int threads)
{
    /* Instances (rows) dealt round-robin: a target block is written by its row's thread only, and
       each thread walks the points in order, taking the entries of its own rows, so that every
       point's W blocks are read once per thread (not once per entry) and every target block sums
       its points in ascending order, whatever the number of threads. W V⁻¹ g_p (the right-hand
       side's point term) comes from the same y = W_e V_p⁻¹: a column is one instance's, so its
       thread alone sums it, over the points in ascending order too.
       Blocks are stored column by column (o[j·ka + i]) and y = W_e V_p⁻¹ transposed (y[b·ka + i]), so
       that the innermost loop runs along contiguous memory in both: it vectorises, and each entry
       is summed in the same order as element by element. */
    #pragma omp parallel num_threads(threads) if (threads > 1)
    {
        const i64 thread = omp_get_thread_num(), team = omp_get_num_threads();
        double *restrict y = malloc(sizeof(double) * 3 * (size_t)(max_k > 0 ? max_k : 1));
        for (i64 p = 0; p < num_points; ++p) {
            const double *vi = v_inv + 9 * p;
            for (i64 qa = point_ptr[p]; qa < point_ptr[p + 1]; ++qa) {
                const i64 g = point_major_instance[qa];
                if (g % team != thread)
                    continue;
                const i64 ka = instance_k[g];
                const double *wa = w_point_major + point_major_offset[qa];
                for (i64 i = 0; i < ka; ++i)
                    for (int b = 0; b < 3; ++b)
                        y[b * ka + i] = wa[3 * i] * vi[b] + wa[3 * i + 1] * vi[3 + b] + wa[3 * i + 2] * vi[6 + b];
                const double *gp = g_points + 3 * p;
                const i64 *columns = instance_columns + instance_column_ptr[g];
                for (i64 i = 0; i < ka; ++i)
                    if (columns[i] >= 0)
                        w_v_inv_g[columns[i]] += y[i] * gp[0] + y[ka + i] * gp[1] + y[2 * ka + i] * gp[2];
                i64 t = target_ptr[g];
                for (i64 q = qa; q < point_ptr[p + 1]; ++q) {
                    const i64 gb = point_major_instance[q];
                    while (target_col[t] != gb)                 /* both ascending in g': a merge, not a search */
                        ++t;
                    const i64 kb = instance_k[gb];
                    const double *wb = w_point_major + point_major_offset[q];
                    double *restrict o = out + target_offset[t];
                    if (ka == 6 && kb == 6) {                   /* poses: the hot case, fixed trip counts */
                        for (int j = 0; j < 6; ++j) {
                            const double w0 = wb[3 * j], w1 = wb[3 * j + 1], w2 = wb[3 * j + 2];
                            for (int i = 0; i < 6; ++i)
                                o[6 * j + i] += y[i] * w0 + y[6 + i] * w1 + y[12 + i] * w2;
                        }
                        continue;
                    }
                    for (i64 j = 0; j < kb; ++j) {
                        const double w0 = wb[3 * j], w1 = wb[3 * j + 1], w2 = wb[3 * j + 2];
                        for (i64 i = 0; i < ka; ++i)
                            o[j * ka + i] += y[i] * w0 + y[ka + i] * w1 + y[2 * ka + i] * w2;
                    }
                }
            }
        }
        free(y);
    }
}

#define POINT_BLOCKS_PREFETCH 8

void point_blocks(const double *w, const double *r, const double *Jp, i64 num_types, const double *const *jacobians,
                  const i64 *jacobian_k, const i64 *obs_entry, i64 M, const i64 *point_obs_ptr, const i64 *point_obs,
                  i64 num_points, const i64 *point_major_offset, double *V, double *g_points, double *w_point_major,
                  int threads)
{
    /* The observations of a point lie anywhere in the (image-major) arrays, which the coupling loop
       has just pushed out of the cache: each one's rows are prefetched POINT_BLOCKS_PREFETCH
       observations ahead (S benchmark, after coupling_blocks: median 3.5 -> 2.3 ms). */
    const i64 num_listed = point_obs_ptr[num_points];
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 p = 0; p < num_points; ++p) {
        double *Vp = V + 9 * p, *gp = g_points + 3 * p;
        for (i64 s = point_obs_ptr[p]; s < point_obs_ptr[p + 1]; ++s) {
            const i64 m = point_obs[s];
            if (s + POINT_BLOCKS_PREFETCH < num_listed) {
                const i64 ahead = point_obs[s + POINT_BLOCKS_PREFETCH];
                __builtin_prefetch(Jp + 6 * ahead);
                __builtin_prefetch(r + 2 * ahead);
                __builtin_prefetch(w + ahead);
                for (i64 t = 0; t < num_types; ++t) {
                    const double *J = jacobians[t] + 2 * jacobian_k[t] * ahead;
                    __builtin_prefetch(J);
                    __builtin_prefetch(J + 2 * jacobian_k[t] - 1);       /* the rows' last line */
                    __builtin_prefetch(obs_entry + t * M + ahead);
                }
            }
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

void column_gradient(const double *w, const double *r, i64 M, i64 num_types, const double *const *jacobians,
                     const i64 *jacobian_k, const i64 *obs_instance, const i64 *instance_columns,
                     const i64 *instance_column_ptr, double *out)
{
    for (i64 t = 0; t < num_types; ++t) {
        const i64 k = jacobian_k[t];
        for (i64 m = 0; m < M; ++m) {
            const i64 g = obs_instance[t * M + m];
            if (g < 0)
                continue;
            const i64 *columns = instance_columns + instance_column_ptr[g];
            const double *J = jacobians[t] + 2 * k * m;
            const double wr0 = w[m] * r[2 * m], wr1 = w[m] * r[2 * m + 1];
            for (i64 i = 0; i < k; ++i)
                if (columns[i] >= 0)
                    out[columns[i]] += J[i] * wr0 + J[k + i] * wr1;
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
                    const double v = B[j * ka + i];          /* blocks column by column */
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

/* Z ← the entries of (L Lᵀ)⁻¹ on the pattern of the factor of supernodal_cholesky, in its panels' layout
 * (the lower triangle of each diagonal block and the rows below it; Z zeroed by the caller), supernodes
 * from the last to the first by Takahashi's equations in blocks: with Ŷ = L_RJ L_JJ⁻¹,
 *     Z_RJ = −Z_RR Ŷ,    Z_JJ = (L_JJ L_JJᵀ)⁻¹ − Ŷᵀ Z_RJ,
 * Z_RR gathered from the panels of the later supernodes that own R's columns (the rows R below a
 * supernode are a clique of the filled graph: all of Z_RR is on the pattern). `snode_of` (n) gives each
 * column's supernode; `map`, `stamp` (n) are work (stamp zeroed); `gathered` ≥ max r², `scaled` ≥
 * max r·w doubles. Returns 0, or s + 1 when supernode s's Z_RR is not on the pattern or potri fails. */
i64 supernodal_selected_inverse(i64 num_snodes, const i64 *snode_col, const i64 *row_ptr, const i64 *rows,
                                const i64 *panel_offset, const i64 *snode_of, const double *L, double *Z, i64 *map,
                                i64 *stamp, double *gathered, double *scaled, const void *trsm_ptr,
                                const void *gemm_ptr, const void *potri_ptr)
{
    trsm_fn trsm = (trsm_fn)trsm_ptr;
    gemm_fn gemm = (gemm_fn)gemm_ptr;
    potrf_fn potri = (potrf_fn)potri_ptr;          /* the same arguments as potrf */
    char right = 'R', lower = 'L', trans = 'T', notrans = 'N', nonunit = 'N';
    double one = 1.0, minus_one = -1.0, zero = 0.0;
    for (i64 s = num_snodes - 1; s >= 0; --s) {
        const i64 c0 = snode_col[s], w = snode_col[s + 1] - c0, r = row_ptr[s + 1] - row_ptr[s], m = w + r;
        const i64 *R = rows + row_ptr[s];
        const double *P = L + panel_offset[s];
        double *Q = Z + panel_offset[s];
        int wi = (int)w, ri = (int)r, mi = (int)m, info = 0;
        if (r > 0) {
            for (i64 j = 0; j < w; ++j)                               /* Ŷ = L_RJ L_JJ⁻¹ (r × w) */
                for (i64 i = 0; i < r; ++i)
                    scaled[i + j * r] = P[w + i + j * m];
            trsm(&right, &lower, &notrans, &nonunit, &ri, &wi, &one, (double *)P, &mi, scaled, &ri);
            i64 owner = -1, ow = 0, om = 0;
            const double *QK = NULL;
            for (i64 j = 0; j < r; ++j) {                             /* Z_RR, both triangles */
                const i64 K = snode_of[R[j]];
                if (K != owner) {
                    owner = K;
                    ow = snode_col[K + 1] - snode_col[K];
                    om = ow + row_ptr[K + 1] - row_ptr[K];
                    QK = Z + panel_offset[K];
                    for (i64 i = 0; i < ow; ++i) {
                        map[snode_col[K] + i] = i;
                        stamp[snode_col[K] + i] = K + 1;
                    }
                    for (i64 i = 0; i < om - ow; ++i) {
                        map[rows[row_ptr[K] + i]] = ow + i;
                        stamp[rows[row_ptr[K] + i]] = K + 1;
                    }
                }
                const i64 jj = R[j] - snode_col[K];
                for (i64 i = j; i < r; ++i) {
                    if (stamp[R[i]] != K + 1 || map[R[i]] < jj)
                        return s + 1;
                    gathered[i + j * r] = gathered[j + i * r] = QK[map[R[i]] + jj * om];
                }
            }
            gemm(&notrans, &notrans, &ri, &wi, &ri, &minus_one, gathered, &ri, scaled, &ri, &zero, Q + w, &mi);
        }
        for (i64 j = 0; j < w; ++j)                                   /* (L_JJ L_JJᵀ)⁻¹, lower */
            for (i64 i = j; i < w; ++i)
                Q[i + j * m] = P[i + j * m];
        potri(&lower, &wi, Q, &mi, &info);
        if (info != 0)
            return s + 1;
        if (r > 0)
            gemm(&trans, &notrans, &wi, &wi, &ri, &minus_one, scaled, &ri, Q + w, &mi, &one, Q, &mi);
    }
    return 0;
}

/* ---- S⁻¹ blocks of the statistics (stats/schur_inverse.py) ------------------------------------- */

/* S⁻¹[r, c] (n × n): from the dense inverse (its strict upper triangle, row-major, and its diagonal
 * apart: Factorization.invert_in_place) or, when it is NULL, from S⁻¹ on S's symmetric pattern (CSC:
 * indptr, ascending row indices, values) by bisection in column c; NAN off the pattern.
 * (A lower bound, not find_column's: this form ran the outlier tests of a sparse block 1.6× as fast.) */
static inline double inverse_entry(const double *dense, const double *diagonal, i64 n, const i64 *indptr,
                                   const i64 *indices, const double *values, i64 r, i64 c)
{
    if (dense)
        return r == c ? diagonal[r] : r < c ? dense[r * n + c] : dense[c * n + r];
    i64 a = indptr[c], b = indptr[c + 1];
    while (a < b) {
        const i64 mid = a + (b - a) / 2;
        if (indices[mid] < r)
            a = mid + 1;
        else
            b = mid;
    }
    return a < indptr[c + 1] && indices[a] == r ? values[a] : NAN;
}

/* Per point p (entries start[p] .. start[p] + count[p]: columns column[e], W rows w[e] (3,)):
   y[e] = Σ_f S⁻¹[column[e], column[f]] w[f] (the rows of S⁻¹[K_p, K_p] W_p, K_p × 3) and
   q[p] = Σ_e w[e]ᵀ y[e] (W_pᵀ S⁻¹ W_p, 3×3 row-major); S⁻¹ as inverse_entry reads it (stats/schur_inverse.py) */
void coupling_inverse(const double *inverse, const double *diagonal, i64 n, const i64 *indptr, const i64 *indices,
                      const double *values, const i64 *start, const i64 *count, i64 num_points, const i64 *column,
                      const double *w, double *y, double *q, int threads)
{
    #pragma omp parallel for schedule(dynamic, 1) num_threads(threads) if (threads > 1)
    for (i64 p = 0; p < num_points; ++p) {
        const i64 s = start[p], k = count[p];
        for (i64 e = 3 * s; e < 3 * (s + k); ++e)
            y[e] = 0.0;
        for (i64 e = s; e < s + k; ++e) {        /* S⁻¹ is symmetric: each entry read once, for y[e] and y[f] */
            const i64 ce = column[e];
            const double we0 = w[3 * e], we1 = w[3 * e + 1], we2 = w[3 * e + 2],
                         v = inverse_entry(inverse, diagonal, n, indptr, indices, values, ce, ce);
            double y0 = v * we0, y1 = v * we1, y2 = v * we2;
            for (i64 f = e + 1; f < s + k; ++f) {
                const double u = inverse_entry(inverse, diagonal, n, indptr, indices, values, ce, column[f]);
                y0 += u * w[3 * f];
                y1 += u * w[3 * f + 1];
                y2 += u * w[3 * f + 2];
                y[3 * f] += u * we0;
                y[3 * f + 1] += u * we1;
                y[3 * f + 2] += u * we2;
            }
            y[3 * e] += y0;
            y[3 * e + 1] += y1;
            y[3 * e + 2] += y2;
        }
        double qp[9] = {0.0};
        for (i64 e = s; e < s + k; ++e)
            for (int a = 0; a < 3; ++a)
                for (int b = 0; b < 3; ++b)
                    qp[3 * a + b] += w[3 * e + a] * y[3 * e + b];
        for (int a = 0; a < 9; ++a)
            q[9 * p + a] = qp[a];
    }
}

/* Index of column c among the columns[lo, hi) (ascending) that hold it */
static inline i64 find_column(const i64 *columns, i64 lo, i64 hi, i64 c)
{
    while (hi - lo > 1) {
        const i64 mid = lo + (hi - lo) / 2;
        if (columns[mid] <= c)
            lo = mid;
        else
            hi = mid;
    }
    return lo;
}

/* Redundancy block R_m = I − H_m (2×2, symmetrised) per observation m (stats/outliers.py): C_m (2×kc) on
   columns cols[m] (−1: none), S⁻¹ on them as inverse_entry reads it, E_m (2×3), p = point[m] (−1: no
   point columns):
   H = C S⁻¹ Cᵀ + [p ≥ 0] (F Q_p Fᵀ − F Bᵀ − B Fᵀ + F Eᵀ), F = E V_p⁻¹, B = Σ_k C[:, k] y[e(p, cols[m][k])],
   e(p, c) the entry of column c among point p's count[p] entries from start[p] (columns ascending). */
void observation_redundancy(const i64 *cols, const double *C, const double *inverse, const double *diagonal,
                            i64 n, const i64 *indptr, const i64 *indices, const double *values, const double *E, const i64 *point, i64 num,
                            i64 kc, const i64 *start, const i64 *count, const i64 *column, const double *y,
                            const double *q, const double *v_inv, double *out, int threads)
{
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 m = 0; m < num; ++m) {
        const i64 *cm = cols + m * kc;
        const double *c0 = C + 2 * kc * m, *c1 = c0 + kc, *e = E + 6 * m;
        double h[4] = {0.0, 0.0, 0.0, 0.0};
        for (i64 k = 0; k < kc; ++k) {                   /* C S⁻¹ Cᵀ over the own columns */
            if (cm[k] < 0)
                continue;
            double t0 = 0.0, t1 = 0.0;
            for (i64 l = 0; l < kc; ++l)
                if (cm[l] >= 0) {
                    const double u = inverse_entry(inverse, diagonal, n, indptr, indices, values, cm[k], cm[l]);
                    t0 += u * c0[l];
                    t1 += u * c1[l];
                }
            h[0] += c0[k] * t0;
            h[1] += c0[k] * t1;
            h[2] += c1[k] * t0;
            h[3] += c1[k] * t1;
        }
        const i64 p = point[m];
        if (p >= 0) {
            const double *vi = v_inv + 9 * p, *qp = q + 9 * p;
            double b[6] = {0.0}, f[6], fq[6];
            for (i64 k = 0; k < kc; ++k) {
                if (cm[k] < 0)
                    continue;
                const double *yk = y + 3 * find_column(column, start[p], start[p] + count[p], cm[k]);
                for (int i = 0; i < 3; ++i) {
                    b[i] += c0[k] * yk[i];
                    b[3 + i] += c1[k] * yk[i];
                }
            }
            for (int a = 0; a < 2; ++a)
                for (int j = 0; j < 3; ++j)
                    f[3 * a + j] = e[3 * a] * vi[j] + e[3 * a + 1] * vi[3 + j] + e[3 * a + 2] * vi[6 + j];
            for (int a = 0; a < 2; ++a)
                for (int j = 0; j < 3; ++j)
                    fq[3 * a + j] = f[3 * a] * qp[j] + f[3 * a + 1] * qp[3 + j] + f[3 * a + 2] * qp[6 + j];
            for (int a = 0; a < 2; ++a)
                for (int c = 0; c < 2; ++c) {
                    double v = 0.0;
                    for (int i = 0; i < 3; ++i)
                        v += fq[3 * a + i] * f[3 * c + i] - f[3 * a + i] * b[3 * c + i] - b[3 * a + i] * f[3 * c + i]
                             + f[3 * a + i] * e[3 * c + i];
                    h[2 * a + c] += v;
                }
        }
        double *o = out + 4 * m;
        o[0] = 1.0 - h[0];
        o[1] = o[2] = -0.5 * (h[1] + h[2]);
        o[3] = 1.0 - h[3];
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

/* ---- the renderer's per-pixel loops (simulate/raycast.py) -------------------------------------- */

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

/* d = rotation (3, 3) · ray (3,), the ray's direction in the world */
static inline void world_ray(const double *rotation, const float *ray, double d[3])
{
    for (int a = 0; a < 3; ++a)
        d[a] = rotation[3 * a] * ray[0] + rotation[3 * a + 1] * ray[1] + rotation[3 * a + 2] * ray[2];
}

/* First hit of the rays origin + t·rotation·rays[k] (pixel k = row·width + column) with the terrain (the
 * height field `field` (fh, fw, 3): height, ∂z/∂x, ∂z/∂y on the grid terrain = (lo x, lo y, step,
 * base), Newton from the plane z = base; fh = 0: the plane itself) and the boxes box_ids (K,) tested
 * over their pixel rectangles rect (K, 4) = (c0, c1, r0, r1). Out per ray: t (inf: sky), material
 * (0 sky, 1 ground, 2 roof, 3 wall), box (−1: none), unit normal (3). */
void trace_scene(const double *origin, const double *rotation, const float *rays, i64 n, i64 width,
                 const float *field, i64 fh,
                 i64 fw, const double *terrain, int iterations, const double *box_lo, const double *box_hi,
                 const i64 *box_ids, const i64 *rect, i64 num_boxes, float *t_out, int8_t *material, i64 *box_out,
                 float *normal, int threads)
{
    const double inv_step = 1.0 / terrain[2], base = terrain[3];
    const i64 rows = n / width;
    double *slab = malloc(sizeof(double) * 6 * (num_boxes > 0 ? num_boxes : 1));   /* lo − origin, hi − origin */
    for (i64 q = 0; q < num_boxes; ++q)
        for (int a = 0; a < 3; ++a) {
            slab[6 * q + a] = box_lo[3 * box_ids[q] + a] - origin[a];
            slab[6 * q + 3 + a] = box_hi[3 * box_ids[q] + a] - origin[a];
        }
    #pragma omp parallel num_threads(threads) if (threads > 1)
    {
        i64 *in_row = malloc(sizeof(i64) * (num_boxes > 0 ? num_boxes : 1));
        #pragma omp for schedule(dynamic, 4)
        for (i64 r = 0; r < rows; ++r) {
            i64 m = 0;
            for (i64 q = 0; q < num_boxes; ++q)
                if (rect[4 * q + 2] <= r && r < rect[4 * q + 3])
                    in_row[m++] = q;
            double t_previous = NAN;        /* the row's previous terrain hit: Newton's start */
            for (i64 c = 0; c < width; ++c) {
                const i64 k = r * width + c;
                double d[3];
                world_ray(rotation, rays + 3 * k, d);
                double t = INFINITY, z[3] = {0.0, 0.0, 0.0};
                if (fh > 0) {
                    if (d[2] < -1e-9) {     /* Newton on z(t) − h(xy(t)), until the step is below 0.1 mm */
                        double tt = isfinite(t_previous) ? t_previous : (base - origin[2]) / d[2];
                        for (int it = 0; it < iterations; ++it) {
                            bilinear3(field, fh, fw, (origin[0] + tt * d[0] - terrain[0]) * inv_step,
                                      (origin[1] + tt * d[1] - terrain[1]) * inv_step, z);
                            const double delta = (origin[2] + tt * d[2] - z[0]) / (d[2] - z[1] * d[0] - z[2] * d[1]);
                            tt -= delta;
                            if (fabs(delta) < 1e-4)
                                break;
                        }
                        if (tt > 0)
                            t = tt;
                    }
                    t_previous = t;
                } else if (d[2] < 0.0) {
                    const double tt = (base - origin[2]) / d[2];
                    if (tt > 0)
                        t = tt;
                }
                t = (float)t;                        /* the hit is held as float32: boxes compare with it */
                i64 hit_box = -1, hit_axis = 2;
                double inv[3] = {0.0, 0.0, 0.0};
                int have_inv = 0;
                for (i64 e = 0; e < m; ++e) {
                    const i64 q = in_row[e];
                    if (c < rect[4 * q] || c >= rect[4 * q + 1])
                        continue;
                    if (!have_inv) {
                        for (int a = 0; a < 3; ++a)
                            inv[a] = d[a] != 0.0 ? 1.0 / d[a] : 0.0;
                        have_inv = 1;
                    }
                    const double *l = slab + 6 * q, *u = l + 3;
                    double t_near = -INFINITY, t_far = INFINITY;
                    i64 ax = 0;
                    for (int a = 0; a < 3; ++a) {
                        if (d[a] == 0.0) {
                            if (l[a] > 0.0 || u[a] < 0.0)
                                t_near = INFINITY;
                            continue;
                        }
                        double t0 = l[a] * inv[a], t1 = u[a] * inv[a];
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
                    if (t_near <= t_far && t_near > 0.0 && t_near < t) {
                        t = (float)t_near;
                        hit_box = box_ids[q];
                        hit_axis = ax;
                    }
                }
                float *nrm = normal + 3 * k;
                nrm[0] = nrm[1] = nrm[2] = 0.0f;
                t_out[k] = (float)t;
                box_out[k] = hit_box;
                if (hit_box >= 0) {
                    material[k] = hit_axis == 2 ? 2 : 3;
                    nrm[hit_axis] = d[hit_axis] > 0 ? -1.0f : 1.0f;
                } else if (isfinite(t)) {            /* the terrain: the gradient of Newton's last step */
                    material[k] = 1;
                    const double s = 1.0 / sqrt(z[1] * z[1] + z[2] * z[2] + 1.0);
                    nrm[0] = (float)(-z[1] * s); nrm[1] = (float)(-z[2] * s); nrm[2] = (float)s;
                } else
                    material[k] = 0;
            }
        }
        free(in_row);
    }
    free(slab);
}

/* A mip pyramid of uint8 albedo·255: level l (shape[2l] rows, shape[2l+1] columns) has texels of
 * texel·2^l; texel (i, j) of level 0 is centred at world origin + texel·(j, i), level l's (i, j) at
 * level-0 coordinates 2^l·(j, i). Outside: repeated (wrap) or `border`. */
typedef struct {
    const uint8_t *const *level;
    const i64 *shape;
    int num_levels, wrap;
    double origin[2], texel, border, inv_texel;
} texture_t;

static texture_t texture_of(const void *levels, const i64 *shapes, const double *params)
{
    texture_t x = {(const uint8_t *const *)levels, shapes, (int)params[0], (int)params[5],
                   {params[1], params[2]}, params[3], params[4], 1.0 / params[3]};
    return x;
}

static inline double texel_at(const texture_t *x, int l, i64 h, i64 w, i64 i, i64 j)
{
    if (x->wrap) {
        i %= h; j %= w;
        i += i < 0 ? h : 0; j += j < 0 ? w : 0;
    } else if (i < 0 || j < 0 || i >= h || j >= w)
        return x->border;
    return x->level[l][i * w + j];
}

static inline double bilinear_level(const texture_t *x, int l, double gx, double gy)
{
    if (!(fabs(gx) < 1e15 && fabs(gy) < 1e15))
        return x->border;
    i64 j = (i64)gx, i = (i64)gy;                 /* floor without a libm call */
    j -= j > gx;
    i -= i > gy;
    const i64 h = x->shape[2 * l], w = x->shape[2 * l + 1];
    const double fx = gx - (double)j, fy = gy - (double)i;
    double a, b, c, e;
    if (i >= 0 && j >= 0 && i + 1 < h && j + 1 < w) {        /* inside: no border or wrap */
        const uint8_t *p = x->level[l] + i * w + j;
        a = p[0]; b = p[1]; c = p[w]; e = p[w + 1];
    } else {
        a = texel_at(x, l, h, w, i, j); b = texel_at(x, l, h, w, i, j + 1);
        c = texel_at(x, l, h, w, i + 1, j); e = texel_at(x, l, h, w, i + 1, j + 1);
    }
    return (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * c + fx * e);
}

/* Albedo in [0, 1] at world texture coordinates (a, b) for a pixel footprint (world units): bilinear
 * in the two levels about log2(footprint / texel), linear between them. */
static double sample_texture(const texture_t *x, double a, double b, double footprint)
{
    double level = log2((footprint > 1e-12 ? footprint : 1e-12) * x->inv_texel);
    level = level < 0.0 ? 0.0 : (level > x->num_levels - 1.0 ? x->num_levels - 1.0 : level);
    const int lo = (int)level, hi = lo + 1 < x->num_levels ? lo + 1 : lo;
    const double frac = level - lo, u = (a - x->origin[0]) * x->inv_texel, v = (b - x->origin[1]) * x->inv_texel;
    const double s_lo = 1.0 / (double)((i64)1 << lo), s_hi = 1.0 / (double)((i64)1 << hi);   /* exact */
    double value = (1.0 - frac) * bilinear_level(x, lo, u * s_lo, v * s_lo);
    if (frac > 0.0)
        value += frac * bilinear_level(x, hi, u * s_hi, v * s_hi);
    return value * (1.0 / 255.0);
}

/* The 8-bit grey image (n,) of the traced rays: albedo (ground texture on ground and roofs, the roof's
 * gain; the façade atlas on walls, wall = (band length, atlas band height, bands)) at each pixel's
 * footprint t / (focal·|d|) / sqrt(max(cos incidence, 0.05)), Lambert shading ambient + (1 − ambient)
 * ·max(n·sun, 0), sky 0.72 + 0.2·d_z/|d|, times scale·vignette[k], plus noise[k] (NULL: none), rounded
 * and clipped. photometry = (focal, ambient, scale, sun x, y, z). */
void shade_pixels(const double *origin, const double *rotation, const float *rays, i64 n, const float *t, const int8_t *material,
                  const i64 *box, const float *normal, const float *vignette, const float *noise,
                  const double *photometry, const void *ground_levels, const i64 *ground_shapes,
                  const double *ground_params, const void *facade_levels, const i64 *facade_shapes,
                  const double *facade_params, const double *box_lo, const double *box_hi, const double *box_gain,
                  const double *box_start, const double *wall, uint8_t *image, int threads)
{
    const texture_t ground = texture_of(ground_levels, ground_shapes, ground_params);
    const texture_t facade = texture_of(facade_levels, facade_shapes, facade_params);
    const double focal = photometry[0], ambient = photometry[1], scale = photometry[2];
    const double *sun = photometry + 3;
    const double band_m = wall[0], band_h = wall[1];
    const i64 bands = (i64)wall[2];
    #pragma omp parallel for schedule(dynamic, 4096) num_threads(threads) if (threads > 1)
    for (i64 k = 0; k < n; ++k) {
        double d[3];
        world_ray(rotation, rays + 3 * k, d);
        const double norm = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        const float *nrm = normal + 3 * k;
        double value;
        if (material[k] == 0)
            value = 0.72 + 0.2 * d[2] / norm;
        else {
            const double cos_inc = fabs(nrm[0] * d[0] + nrm[1] * d[1] + nrm[2] * d[2]) / norm;
            const double footprint = t[k] / (focal * norm * sqrt(cos_inc > 0.05 ? cos_inc : 0.05));
            const double p[3] = {origin[0] + t[k] * d[0], origin[1] + t[k] * d[1], origin[2] + t[k] * d[2]};
            double albedo;
            if (material[k] != 3) {
                albedo = sample_texture(&ground, p[0], p[1], footprint);
                if (material[k] == 2)
                    albedo *= box_gain[box[k]];
            } else {                     /* s runs counter-clockwise round the box from its lo corner */
                const i64 b = box[k];
                const double *lo = box_lo + 3 * b, *hi = box_hi + 3 * b;
                const double sx = hi[0] - lo[0], sy = hi[1] - lo[1], rx = p[0] - lo[0], ry = p[1] - lo[1];
                double along, offset;
                int face;
                if (nrm[1] < -0.5f) { face = 0; along = rx; offset = 0.0; }
                else if (nrm[0] > 0.5f) { face = 1; along = ry; offset = sx; }
                else if (nrm[1] > 0.5f) { face = 2; along = sx - rx; offset = sx + sy; }
                else { face = 3; along = sy - ry; offset = sx + sy + sx; }
                const double s = box_start[b] + 1.0 + offset + along + face;
                const double band = floor(s / band_m);
                i64 row = (i64)band % bands;
                row += row < 0 ? bands : 0;
                albedo = sample_texture(&facade, s - band * band_m, row * band_h + (p[2] - lo[2]), footprint);
            }
            const double lit = nrm[0] * sun[0] + nrm[1] * sun[1] + nrm[2] * sun[2];
            value = albedo * (ambient + (1.0 - ambient) * (lit > 0.0 ? lit : 0.0));
        }
        value = scale * value * vignette[k] + (noise ? noise[k] : 0.0f);
        image[k] = (uint8_t)(value < 0.0 ? 0 : (value >= 254.5 ? 255 : (int)(value + 0.5)));   /* rounded, clipped */
    }
}

/* ---- the normal distribution's upper tail (distributions.py) ----------------------------------- */

/* out[i] = ln P(Z > x[i]) = ln(erfc(x/√2)/2); for x > 30 (erfc(x/√2) < 1e-197, underflowing beyond
 * 38.5) the asymptotic series ln φ(x)/x + ln(1 − 1/x² + 3/x⁴ − 15/x⁶ + …), 9 terms: the first omitted
 * below 1e-19 there; for x < 0, ln(1 − Φ(x)) = log1p(−erfc(|x|/√2)/2). */
void log_normal_sf(const double *x, i64 n, double *out, int threads)
{
    const double sqrt_half = 0.70710678118654752440, half_log_2pi = 0.91893853320467274178;
    #pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
    for (i64 i = 0; i < n; ++i) {
        const double v = x[i];
        if (v > 30.0) {
            const double w = 1.0 / (v * v);
            double series = 0.0, term = 1.0;
            for (int k = 1; k <= 9; ++k) {
                term *= -(2 * k - 1) * w;
                series += term;
            }
            out[i] = -0.5 * v * v - log(v) - half_log_2pi + log1p(series);
        } else if (v >= 0.0 || v != v) {
            out[i] = log(0.5 * erfc(v * sqrt_half));
        } else {
            out[i] = log1p(-0.5 * erfc(-v * sqrt_half));
        }
    }
}
