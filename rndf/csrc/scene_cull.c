/* Culling a planning scene's points by a robot's link bounding spheres, for one call of B
 * configurations (rndf/scene_cull.py binds it; server/rndf_server/culling.py uses it).
 *
 * For configuration b: the links' poses by the chain's joint program (FK), every bounding
 * sphere's centre c_s in the base frame, and then
 *
 *   candidates: the scene's points p with |p - c_s| <= r_s + threshold for some sphere s,
 *               each point once, sorted by point index (the pairs the network evaluates);
 *   bound:      min over s and p of |p - c_s| - r_s, exact, with its point and the link of
 *               its sphere (the culled points' lower bound).
 *
 * The scene's grid (built once per scene revision in scene_cull.py) keeps the points sorted
 * by cell, and per cell a lower bound of the distance from the cell's centre to the nearest
 * point (from a distance transform of the occupied cells) and a point near the cell, so that
 * a sphere far from every point costs one lookup, and a near one scans only the cells of its
 * reach. The answers are those of the KD-tree queries of culling.py's numpy path.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define RNDF_CULL_ABI 2 /* scene_cull.py's _ABI: change both with the structs or the entry point */

struct rndf_cull_chain {
    int n_steps;   /* joints of the URDF's tree, parents first; step i writes frame slot i + 1 */
    int n_slots;   /* frames: slot 0 is the root */
    int n_joints;  /* columns of q */
    int n_spheres;
    const int *parent;        /* (n_steps,) the parent's frame slot */
    const double *origin;     /* (n_steps, 4, 4) the joint's origin, row major */
    const int *kind;          /* (n_steps,) 0 fixed, 1 revolute or continuous, 2 prismatic */
    const double *axis;       /* (n_steps, 3) unit axes */
    const int *column;        /* (n_steps,) the joint's column of q (-1: fixed) */
    const int *sphere_slot;   /* (n_spheres,) the frame slot of the sphere's link */
    const int *sphere_link;   /* (n_spheres,) the model's link index of the sphere */
    const double *center;     /* (n_spheres, 3) in the link's frame */
    const double *radius;     /* (n_spheres,) */
};

struct rndf_cull_grid {
    int dims[3];
    int n_points;
    double lo[3];      /* the points' least corner, and the grid's: cell (i, j, k) spans lo + [i, i + 1) * h, ... */
    double h;
    double hi[3];      /* the points' greatest corner: [lo, hi] is their bounding box */
    const int *cell_start; /* (cells + 1,) cell c's points are [cell_start[c], cell_start[c + 1]) */
    const double *xyz;     /* (n_points, 3) the points in cell order */
    const int *index;      /* (n_points,) their indices in the scene */
    const float *lower;    /* (cells,) at most the distance from the cell's centre to any point */
    const int *near;       /* (cells,) the cell order index of a point near the cell */
};

int rndf_cull_abi(void) { return RNDF_CULL_ABI; }

long rndf_cull_sizeof_chain(void) { return (long)sizeof(struct rndf_cull_chain); }

long rndf_cull_sizeof_grid(void) { return (long)sizeof(struct rndf_cull_grid); }

/* a (3x4, row major) = b (3x4) * c (4x4 with the last row 0 0 0 1) */
static void compose(double *a, const double *b, const double *c) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 4; j++) {
            double v = b[i * 4 + 0] * c[0 * 4 + j] + b[i * 4 + 1] * c[1 * 4 + j] + b[i * 4 + 2] * c[2 * 4 + j];
            if (j == 3) v += b[i * 4 + 3];
            a[i * 4 + j] = v;
        }
}

/* frames (n_slots, 3, 4) of one configuration */
static void chain_frames(const struct rndf_cull_chain *chain, const double *q, double *frames) {
    static const double identity[12] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0};
    memcpy(frames, identity, sizeof identity);
    for (int i = 0; i < chain->n_steps; i++) {
        const double *origin = chain->origin + 16 * i;
        double *out = frames + 12 * (i + 1);
        const double *parent = frames + 12 * chain->parent[i];
        if (chain->kind[i] == 0) {
            compose(out, parent, origin);
            continue;
        }
        const double *a = chain->axis + 3 * i;
        double theta = q[chain->column[i]];
        double motion[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
        if (chain->kind[i] == 1) { /* Rodrigues: I + sin K + (1 - cos) K^2 */
            double s = sin(theta), c = 1.0 - cos(theta);
            double x = a[0], y = a[1], z = a[2];
            motion[0] = 1 + c * (x * x - 1); motion[1] = -s * z + c * x * y; motion[2] = s * y + c * x * z;
            motion[4] = s * z + c * x * y; motion[5] = 1 + c * (y * y - 1); motion[6] = -s * x + c * y * z;
            motion[8] = -s * y + c * x * z; motion[9] = s * x + c * y * z; motion[10] = 1 + c * (z * z - 1);
        } else {
            motion[3] = a[0] * theta; motion[7] = a[1] * theta; motion[11] = a[2] * theta;
        }
        double local[12];
        compose(local, origin, motion);
        double local4[16];
        memcpy(local4, local, sizeof local);
        local4[12] = 0; local4[13] = 0; local4[14] = 0; local4[15] = 1;
        compose(out, parent, local4);
    }
}

static int clamp_cell(double x, double lo, double h, int n) {
    double f = floor((x - lo) / h);
    if (f < 0) return 0;
    if (f > n - 1) return n - 1;
    return (int)f;
}

static double dist3(const double *a, const double *b) {
    double dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
    return sqrt(dx * dx + dy * dy + dz * dz);
}

/* a lower bound of the distance from c to every point: the bounding box's, and the grid's */
static double lower_bound(const struct rndf_cull_grid *g, const double *c) {
    double box = 0, centre[3];
    int cell[3];
    for (int k = 0; k < 3; k++) {
        double e = c[k] < g->lo[k] ? g->lo[k] - c[k] : (c[k] > g->hi[k] ? c[k] - g->hi[k] : 0);
        box += e * e;
        cell[k] = clamp_cell(c[k], g->lo[k], g->h, g->dims[k]);
        centre[k] = g->lo[k] + (cell[k] + 0.5) * g->h;
    }
    long id = ((long)cell[0] * g->dims[1] + cell[1]) * g->dims[2] + cell[2];
    double grid = (double)g->lower[id] - dist3(c, centre);
    box = sqrt(box);
    return grid > box ? grid : box;
}

/* an upper bound: the distance from c to the point recorded near c's (clamped) cell */
static double upper_bound(const struct rndf_cull_grid *g, const double *c) {
    int cell[3];
    for (int k = 0; k < 3; k++) cell[k] = clamp_cell(c[k], g->lo[k], g->h, g->dims[k]);
    long id = ((long)cell[0] * g->dims[1] + cell[1]) * g->dims[2] + cell[2];
    return dist3(c, g->xyz + 3 * (long)g->near[id]);
}

/* the cells of the cube [c - r, c + r] within the grid: lo_cell[3], hi_cell[3]; their count */
static long cube(const struct rndf_cull_grid *g, const double *c, double r, int *lo_cell, int *hi_cell) {
    long count = 1;
    for (int k = 0; k < 3; k++) {
        lo_cell[k] = clamp_cell(c[k] - r, g->lo[k], g->h, g->dims[k]);
        hi_cell[k] = clamp_cell(c[k] + r, g->lo[k], g->h, g->dims[k]);
        count *= hi_cell[k] - lo_cell[k] + 1;
    }
    return count;
}

static double dist2(const double *a, const double *b) {
    double dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
    return dx * dx + dy * dy + dz * dz;
}

/* The ball of radius r about c meets the cells of row (i, j) (all k) in cells [*k0, *k1] at
 * most: the chord of the ball over the row's square, clamped to the grid. Returns 0 where the
 * row's square is farther than r from c. A row's cells are contiguous in the cell order, so
 * their points are one range of it: [cell_start[row + k0], cell_start[row + k1 + 1]). */
static int row_range(const struct rndf_cull_grid *g, const double *c, double r, int i, int j, int *k0, int *k1) {
    double x0 = g->lo[0] + i * g->h, y0 = g->lo[1] + j * g->h;
    double dx = c[0] < x0 ? x0 - c[0] : (c[0] > x0 + g->h ? c[0] - x0 - g->h : 0);
    double dy = c[1] < y0 ? y0 - c[1] : (c[1] > y0 + g->h ? c[1] - y0 - g->h : 0);
    double left = r * r - dx * dx - dy * dy;
    if (left < 0) return 0;
    double half = sqrt(left);
    *k0 = clamp_cell(c[2] - half, g->lo[2], g->h, g->dims[2]);
    *k1 = clamp_cell(c[2] + half, g->lo[2], g->h, g->dims[2]);
    return 1;
}

/* points [from, to) of the cell order: fold the nearest to c into (*best2, *arg): nearer, or
 * as near with a lower scene index */
static void fold_nearest(const struct rndf_cull_grid *g, const double *c, int from, int to, double *best2,
                         int *arg) {
    double b2 = *best2;
    int a = *arg;
    for (int m = from; m < to; m++) {
        double d2 = dist2(c, g->xyz + 3 * (long)m);
        if (d2 < b2 || (d2 == b2 && a >= 0 && g->index[m] < g->index[a])) { b2 = d2; a = m; }
    }
    *best2 = b2;
    *arg = a;
}

/* the nearest point to c (cell order index), given an upper bound `limit` of its distance
 * (one point at most that far exists); its distance in *best */
static int nearest(const struct rndf_cull_grid *g, const double *c, double limit, double *best) {
    int lo_cell[3], hi_cell[3], arg = -1;
    double best2 = limit * limit * (1 + 1e-12) + 1e-300; /* the point at the limit itself counts */
    if (cube(g, c, limit, lo_cell, hi_cell) > g->n_points) { /* more cells than points: every point */
        fold_nearest(g, c, 0, g->n_points, &best2, &arg);
    } else {
        for (int i = lo_cell[0]; i <= hi_cell[0]; i++)
            for (int j = lo_cell[1]; j <= hi_cell[1]; j++) {
                int k0, k1;
                if (!row_range(g, c, limit * (1 + 1e-9), i, j, &k0, &k1)) continue;
                long row = ((long)i * g->dims[1] + j) * g->dims[2];
                fold_nearest(g, c, g->cell_start[row + k0], g->cell_start[row + k1 + 1], &best2, &arg);
            }
    }
    *best = sqrt(best2);
    return arg;
}

static int compare_long(const void *a, const void *b) {
    long x = *(const long *)a, y = *(const long *)b;
    return (x > y) - (x < y);
}

/* The candidates and bounds of n_configs configurations q (B, n_joints) at `threshold`.
 *
 * Writes, per configuration b, its candidates' point indices (sorted, each once) into
 * point[...] from offset starts[b] (starts (B + 1,)), and bound[b], bound_point[b] (the
 * scene's index, -1 without points), bound_link[b]. Returns the number of candidates; -1
 * where they do not fit `capacity`, with *needed a capacity that holds them (call again);
 * -2 where its scratch cannot be allocated. */
long rndf_cull(const struct rndf_cull_chain *chain, const struct rndf_cull_grid *g, long n_configs,
               const double *q, double threshold, long capacity, long *point, long *starts, double *bound,
               int *bound_point, int *bound_link, long *needed) {
    int S = chain->n_spheres;
    size_t bytes = sizeof(double) * (12 * (size_t)chain->n_slots + 3 * (size_t)S + 2 * (size_t)S) +
                   sizeof(int) * (size_t)S;
    double *frames = malloc(bytes);
    unsigned char *mark = calloc((size_t)g->n_points + 1, 1); /* a point already taken for b */
    if (frames == NULL || mark == NULL) {
        free(frames);
        free(mark);
        return -2;
    }
    double *centres = frames + 12 * chain->n_slots; /* (S, 3) */
    double *low = centres + 3 * S;                  /* (S,) lower bound of |p - c_s| */
    double *key = low + S;                          /* (S,) low - r: the bound's order */
    int *order = (int *)(key + S);
    long total = 0;    /* candidates written (deduplicated); once over capacity, an upper bound */
    int overflow = 0;
    starts[0] = 0;
    for (long b = 0; b < n_configs; b++) {
        chain_frames(chain, q + b * chain->n_joints, frames);
        for (int s = 0; s < S; s++) {
            const double *f = frames + 12 * chain->sphere_slot[s], *c = chain->center + 3 * s;
            for (int k = 0; k < 3; k++)
                centres[3 * s + k] = f[4 * k] * c[0] + f[4 * k + 1] * c[1] + f[4 * k + 2] * c[2] + f[4 * k + 3];
            low[s] = lower_bound(g, centres + 3 * s);
            key[s] = low[s] - chain->radius[s];
            order[s] = s;
        }
        /* candidates: the points within reach of some sphere; the bound too where there are
         * any (the least |p - c_s| - r_s is then at a point within reach of sphere s) */
        long segment = total;
        double best = INFINITY;
        int best_point = -1, best_link = -1, best_sphere = S;
        for (int s = 0; s < S; s++) {
            double r = chain->radius[s], reach = r + threshold;
            if (low[s] > reach) continue; /* every point is farther: nothing to scan */
            const double *c = centres + 3 * s;
            double reach2 = reach * reach * (1 + 1e-12); /* within it, sqrt decides exactly */
            int lo_cell[3], hi_cell[3];
            cube(g, c, reach, lo_cell, hi_cell);
            for (int i = lo_cell[0]; i <= hi_cell[0]; i++)
                for (int j = lo_cell[1]; j <= hi_cell[1]; j++) {
                    int k0, k1;
                    if (!row_range(g, c, reach * (1 + 1e-9), i, j, &k0, &k1)) continue;
                    long row = ((long)i * g->dims[1] + j) * g->dims[2];
                    for (int m = g->cell_start[row + k0]; m < g->cell_start[row + k1 + 1]; m++) {
                        double d2 = dist2(c, g->xyz + 3 * (long)m);
                        if (d2 > reach2) continue;
                        double d = sqrt(d2);
                        if (d > reach) continue;
                        if (overflow) {
                            total++; /* past the capacity: every (sphere, point) pair, an upper bound */
                        } else if (!mark[m]) { /* each point once: its cell order index for now */
                            if (total < capacity) {
                                mark[m] = 1;
                                point[total] = m;
                            } else {
                                overflow = 1;
                            }
                            total++;
                        }
                        double value = d - r;
                        if (value < best || (value == best && (s < best_sphere ||
                                             (s == best_sphere && g->index[m] < best_point)))) {
                            best = value; best_point = g->index[m]; best_link = chain->sphere_link[s];
                            best_sphere = s;
                        }
                    }
                }
        }
        if (overflow) { /* from here on counted, not written: clear the marks of what was written */
            for (long i = segment; i < total && i < capacity; i++) mark[point[i]] = 0;
        } else { /* clear the marks, the scene's indices in order */
            for (long i = segment; i < total; i++) {
                mark[point[i]] = 0;
                point[i] = g->index[point[i]];
            }
            qsort(point + segment, (size_t)(total - segment), sizeof(long), compare_long);
        }
        starts[b + 1] = total;
        /* no candidates: the bound by the spheres in the order of their lower bound, each
         * searched exactly until the next one's lower bound cannot beat the best */
        if (starts[b + 1] == starts[b] && g->n_points > 0) {
            for (int s = 1; s < S; s++) { /* insertion sort, stable: S is a few dozen */
                int t = order[s], i = s - 1;
                while (i >= 0 && key[order[i]] > key[t]) { order[i + 1] = order[i]; i--; }
                order[i + 1] = t;
            }
            for (int i = 0; i < S; i++) {
                int s = order[i];
                double r = chain->radius[s];
                if (key[s] > best) break;
                const double *c = centres + 3 * s;
                double limit = isfinite(best) ? best + r : upper_bound(g, c);
                double d;
                int arg = nearest(g, c, limit, &d);
                if (arg < 0) continue; /* none nearer than the best: it cannot win */
                double value = d - r;
                /* ties: the lower sphere index wins (the numpy path's argmin over spheres) */
                if (value < best || (value == best && s < best_sphere)) {
                    best = value; best_point = g->index[arg]; best_link = chain->sphere_link[s];
                    best_sphere = s;
                }
            }
        }
        bound[b] = best;
        bound_point[b] = best_point;
        bound_link[b] = best_link;
    }
    free(frames);
    free(mark);
    if (overflow) {
        *needed = total;
        return -1;
    }
    return total;
}
