/* The composite's outputs assembled from its parts' (rndf/composite_glue.py, rndf/composite.py).

   A composite (the iiwa carrying the Allegro hand) answers for L links and m joints: d (n, L),
   dd_dq (n, L, m) and dd_dp (n, L, 3), row-major float32. Each part (the arm, a hand chain) gives
   its own links' outputs in its own frame; this writes them into the composite's rows in one pass,
   every element of those rows once:

     d[r, link0 + l]                = d_c[r, l]
     g                              = R_r dp_c[r, l]            (R_r the part's frame in the base frame)
     dd_dp[r, link0 + l]            = g
     dd_dq[r, link0 + l, joint0 + j] = dq_c[r, l, j]            (the part's own joints)
     dd_dq[r, link0 + l, a]         = -g . moving[r, :, a]      (the arm's joints a < ma, for a hand part:
                                                                  moving is the velocity at p of a point
                                                                  carried by the hand, per arm joint)
     dd_dq[r, link0 + l, other]     = 0

   Without a pose (the arm) R is the identity and no column is written from moving. The torch path
   of rndf/composite.py computes the same (tests/unit/test_composite.py compares them). */

#include <math.h>
#include <stddef.h>

#define RNDF_GLUE_ABI 6

int rndf_glue_abi(void) { return RNDF_GLUE_ABI; }

/* n rows; L links and m joints of the composite; the part's nl links at link0, its mc joints at
   columns joint0 (mc may be 0); d_c (n, nl); dq_c (n, nl, mc) or NULL (then dd_dq is NULL); dp_c
   (n, nl, 3) or NULL (then dd_dp is NULL and moving is not read); pose rows of 16 floats (a 4 x 4,
   row-major) pose_stride floats apart (0: one pose for every row), NULL for the base frame; moving
   (n, 3, ma) or NULL. */
void rndf_glue_part(long n, int L, int m, int link0, int nl, int joint0, int mc, const float *d_c,
                    const float *dq_c, const float *dp_c, const float *pose, long pose_stride,
                    const float *moving, int ma, float *d, float *dd_dq, float *dd_dp) {
    for (long r = 0; r < n; r++) {
        const float *rot = pose ? pose + r * pose_stride : NULL; /* rows 0-2, columns 0-2 */
        const float *mv = moving ? moving + r * 3 * ma : NULL;   /* (3, ma) */
        for (int l = 0; l < nl; l++) {
            const long out = r * L + link0 + l;
            const long in = r * nl + l;
            d[out] = d_c[in];
            float g[3] = {0.0f, 0.0f, 0.0f};
            if (dp_c) {
                const float *v = dp_c + in * 3;
                for (int i = 0; i < 3; i++)
                    g[i] = rot ? rot[4 * i] * v[0] + rot[4 * i + 1] * v[1] + rot[4 * i + 2] * v[2] : v[i];
                if (dd_dp)
                    for (int i = 0; i < 3; i++) dd_dp[out * 3 + i] = g[i];
            }
            if (!dd_dq) continue;
            /* the row's m columns in one sweep: the arm's joints (through the hand, or the part's
               own for the arm), zeros, the part's own joints, zeros (plain loops: a call to memset
               or memcpy per 23 floats costs more than the stores) */
            float *row = dd_dq + out * m;
            const float *own = dq_c ? dq_c + in * mc : NULL;
            int a = 0;
            if (mv && dp_c)
                for (; a < ma; a++) row[a] = -(g[0] * mv[a] + g[1] * mv[ma + a] + g[2] * mv[2 * ma + a]);
            for (; a < joint0; a++) row[a] = 0.0f;
            for (int j = 0; j < mc; j++) row[joint0 + j] = own[j];
            for (a = joint0 + mc; a < m; a++) row[a] = 0.0f;
        }
    }
}

static void times(const double *a, const double *b, double *out) { /* out = a b, 4 x 4 row-major */
    double t[16];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++)
            t[4 * i + j] = a[4 * i] * b[j] + a[4 * i + 1] * b[4 + j] + a[4 * i + 2] * b[8 + j] + a[4 * i + 3] * b[12 + j];
    for (int i = 0; i < 16; i++) out[i] = t[i];
}

static const double identity[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};

/* One joint of a walk: pose (4 x 4, row-major, z the joint's axis) is the joint's frame at zero;
   record its axis and origin (what the Jacobians need), then move pose by the joint's value: a
   turn about z, or prismatic a shift along it. */
static void joint_step(double *pose, double value, int prismatic, double *axis, double *origin) {
    for (int i = 0; i < 3; i++) {
        axis[i] = pose[4 * i + 2];
        origin[i] = pose[4 * i + 3];
    }
    if (prismatic) {
        for (int i = 0; i < 3; i++) pose[4 * i + 3] += value * pose[4 * i + 2];
        return;
    }
    const double c = cos(value), sn = sin(value);
    for (int i = 0; i < 3; i++) {
        const double x = pose[4 * i], y = pose[4 * i + 1];
        pose[4 * i] = c * x + sn * y;
        pose[4 * i + 1] = c * y - sn * x;
    }
}

/* The hand's frames for n configurations of the arm (row r's joints at q + r * q_stride), as
   rndf.kinematics walks them: each of the nj joints' constant (constants (nj, 16), row-major,
   z its axis), then its motion by q[column] (a turn about z, or prismatic a shift along it);
   after the last, the link's constant tail and the hand mount hand (16 each). Writes the hand
   frame's pose hand_out (n, 16), each of the nc chains' frames hand * mounts[c] into frames
   (nc, n, 16), and where jacobian is not NULL the hand origin's geometric Jacobian (n, 6, ma):
   rows v (its velocity) then w, per q column below ma (zero for joints not on the walk).
   Double inside, float out. */
void rndf_glue_frames(long n, const float *q, long q_stride, int nj, const double *constants, const int *column,
                      const int *prismatic, const double *tail, const double *hand, int nc, const double *mounts,
                      int ma, float *hand_out, float *frames, float *jacobian) {
    double axes[64][3], origins[64][3];
    for (long r = 0; r < n; r++) {
        double pose[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
        const float *row_q = q + r * q_stride;
        for (int s = 0; s < nj && s < 64; s++) {
            times(pose, constants + 16 * s, pose);
            joint_step(pose, row_q[column[s]], prismatic[s], axes[s], origins[s]);
        }
        times(pose, tail, pose);
        times(pose, hand, pose);
        for (int i = 0; i < 16; i++) hand_out[r * 16 + i] = (float)pose[i];
        for (int c = 0; c < nc; c++) {
            double frame[16];
            times(pose, mounts + 16 * c, frame);
            for (int i = 0; i < 16; i++) frames[((long)c * n + r) * 16 + i] = (float)frame[i];
        }
        if (!jacobian) continue;
        float *jac = jacobian + r * 6 * ma;
        for (int i = 0; i < 6 * ma; i++) jac[i] = 0.0f;
        for (int s = 0; s < nj && s < 64; s++) {
            const int j = column[s];
            if (j >= ma) continue;
            const double *w = axes[s];
            if (prismatic[s]) {
                for (int i = 0; i < 3; i++) jac[i * ma + j] = (float)w[i];
                continue;
            }
            const double d[3] = {pose[3] - origins[s][0], pose[7] - origins[s][1], pose[11] - origins[s][2]};
            jac[0 * ma + j] = (float)(w[1] * d[2] - w[2] * d[1]);
            jac[1 * ma + j] = (float)(w[2] * d[0] - w[0] * d[2]);
            jac[2 * ma + j] = (float)(w[0] * d[1] - w[1] * d[0]);
            for (int i = 0; i < 3; i++) jac[(3 + i) * ma + j] = (float)w[i];
        }
    }
}

/* A chain's links' bounding spheres for R rows (rndf.far_field.SphereFarField's answer, compiled):
   row r's joints at q + r * q_stride, its point x[r] (3). The walk as rndf.kinematics: joint s
   follows the turned pose of joint parent[s] (-1: the root) times constants[s], then moves by
   q[column[s]]; link l is joint after[l]'s turned pose (-1: the root) times link_constants[l].
   Link l's spheres: centers (nl, ns, 3) in its frame, radii (nl, ns) (rows padded with a repeat).
   Writes gap (R, nl) = min_i |x - C_i| - r_i; where dd_dx is not NULL, the nearest sphere's unit
   direction u (R, nl, 3) in the root frame; where dd_dq is not NULL, -u . (w_j x (x - o_j)) for
   the revolute joints j that move the link (ancestors (nl, m), 1 where joint column j moves link
   l), -u . w_j for the prismatic, 0 for the others: (R, nl, m). */
void rndf_glue_spheres(long R, const float *q, long q_stride, const float *x, int nj, const double *constants,
                       const int *parent, const int *column, const int *prismatic, int nl, const int *after,
                       const double *link_constants, int ns, const double *centers, const double *radii,
                       const unsigned char *ancestors, int m, float *gap, float *dd_dx, float *dd_dq) {
    double turned[64][16], axes[64][3], origins[64][3], links[64][16];
    for (long r = 0; r < R; r++) {
        const float *row_q = q + r * q_stride;
        const double p[3] = {x[3 * r], x[3 * r + 1], x[3 * r + 2]};
        if (r == 0 || q_stride != 0) { /* one configuration for every row (stride 0): walked once */
            for (int s = 0; s < nj && s < 64; s++) {
                times(parent[s] < 0 ? identity : turned[parent[s]], constants + 16 * s, turned[s]);
                joint_step(turned[s], row_q[column[s]], prismatic[s], axes[s], origins[s]);
            }
            for (int l = 0; l < nl && l < 64; l++)
                times(after[l] < 0 ? identity : turned[after[l]], link_constants + 16 * l, links[l]);
        }
        for (int l = 0; l < nl && l < 64; l++) {
            const double *link = links[l];
            const double off[3] = {p[0] - link[3], p[1] - link[7], p[2] - link[11]};
            double local[3]; /* R^T (x - t) */
            for (int j = 0; j < 3; j++) local[j] = link[j] * off[0] + link[4 + j] * off[1] + link[8 + j] * off[2];
            double best = 0.0, along[3] = {0.0, 0.0, 0.0}, norm = 0.0;
            for (int i = 0; i < ns; i++) {
                const double *c = centers + ((long)l * ns + i) * 3;
                const double v[3] = {local[0] - c[0], local[1] - c[1], local[2] - c[2]};
                const double length = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
                const double g = length - radii[l * ns + i];
                if (i == 0 || g < best) {
                    best = g;
                    norm = length;
                    for (int k = 0; k < 3; k++) along[k] = v[k];
                }
            }
            gap[r * nl + l] = (float)best;
            if (!dd_dx && !dd_dq) continue;
            if (norm < 1e-300) norm = 1e-300;
            double u[3]; /* the unit direction in the root frame: R (v / |v|) */
            for (int i = 0; i < 3; i++)
                u[i] = (link[4 * i] * along[0] + link[4 * i + 1] * along[1] + link[4 * i + 2] * along[2]) / norm;
            if (dd_dx)
                for (int i = 0; i < 3; i++) dd_dx[(r * nl + l) * 3 + i] = (float)u[i];
            if (!dd_dq) continue;
            float *row = dd_dq + (r * nl + l) * m;
            for (int j = 0; j < m; j++) row[j] = 0.0f;
            for (int s = 0; s < nj && s < 64; s++) {
                const int j = column[s];
                if (!ancestors[l * m + j]) continue;
                const double *w = axes[s];
                double v[3];
                if (prismatic[s]) {
                    for (int i = 0; i < 3; i++) v[i] = w[i];
                } else {
                    const double d[3] = {p[0] - origins[s][0], p[1] - origins[s][1], p[2] - origins[s][2]};
                    v[0] = w[1] * d[2] - w[2] * d[1];
                    v[1] = w[2] * d[0] - w[0] * d[2];
                    v[2] = w[0] * d[1] - w[1] * d[0];
                }
                row[j] = (float)(-(u[0] * v[0] + u[1] * v[1] + u[2] * v[2]));
            }
        }
    }
}

/* n points p (n, 3) in the base frame seen from each of nc frames (frames[c] rows of 16 floats,
   row-major, frame_stride floats apart: 0 for one frame for every row; frames nc_stride floats
   apart): points (nc, n, 3) = R^T (p - t). */
void rndf_glue_into(long n, const float *p, int nc, const float *frames, long nc_stride, long frame_stride,
                    float *points) {
    for (int c = 0; c < nc; c++) {
        const float *base = frames + c * nc_stride;
        float *out = points + (long)c * n * 3;
        for (long r = 0; r < n; r++) {
            const float *f = base + r * frame_stride;
            const float d[3] = {p[3 * r] - f[3], p[3 * r + 1] - f[7], p[3 * r + 2] - f[11]};
            for (int j = 0; j < 3; j++) out[3 * r + j] = f[j] * d[0] + f[4 + j] * d[1] + f[8 + j] * d[2];
        }
    }
}

/* ---------------------------------------------------------------- a network held to its box
   rndf/bounded.py's BoundedNetwork in two passes, for float32 on the CPU, with the arithmetic of
   its torch and numpy code in the same order (rndf/domain.py's project and extend,
   rndf/far_field.py's blend_weight), so that the compiled and the torch answers agree to the
   last bits or nearly.

   rndf_box_project: p (n, 3) -> c (n, 3) = p clamped to [lower, upper] (a NaN stays NaN: it is
   "outside" and its answer NaN, refused later), a (n) = |p - c|, rows (R) the rows where c != p,
   in order; returns R, and in *beyond the rows with a >= band (0 where band <= 0). */
long rndf_box_project(long n, const float *p, const float *lower, const float *upper, float band, float *c,
                      float *a, long *rows, long *beyond) {
    long count = 0, far = 0;
    for (long r = 0; r < n; r++) {
        float gap[3];
        int out = 0;
        for (int i = 0; i < 3; i++) {
            const float x = p[3 * r + i];
            float v = x < lower[i] ? lower[i] : x; /* not fmaxf: a NaN must stay NaN */
            v = v > upper[i] ? upper[i] : v;
            c[3 * r + i] = v;
            out |= !(v == x);
            gap[i] = x - v;
        }
        a[r] = sqrtf(gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2]);
        if (out) {
            rows[count++] = r;
            if (band > 0.0f && !(a[r] < band)) far++;
        }
    }
    *beyond = far;
    return count;
}

/* The answer on the R rows beyond the box (rows[i], from rndf_box_project), in place: d (n, L),
   dd_dq (n, L, m) or NULL, dd_dp (n, L, 3) or NULL hold the network's answer at c; they become
   the box bound at p (Domain.extend), and where the spheres' answer is given (s_d (R, L),
   s_dq (R, L, m) where dd_dq, s_dx (R, L, 3) where dd_dp; s_d NULL: the box bound alone) the
   spheres' beyond the band, and within it the blend (1 - w) e + w s, w = smoothstep(a / band). */
void rndf_box_bound(long R, const long *rows, int L, int m, const float *p, const float *c, const float *a,
                    float band, float *d, float *dd_dq, float *dd_dp, const float *s_d, const float *s_dq,
                    const float *s_dx) {
    for (long i = 0; i < R; i++) {
        const long r = rows[i];
        const float ar = a[r];
        float delta[3], free_axis[3];
        for (int k = 0; k < 3; k++) {
            delta[k] = p[3 * r + k] - c[3 * r + k];
            free_axis[k] = delta[k] == 0.0f ? 1.0f : 0.0f; /* c moves with p on these axes */
        }
        const int far = s_d && !(ar < band);
        float w = 0.0f, dw = 0.0f;
        if (s_d && !far) {
            float t = ar / band;
            t = t < 0.0f ? 0.0f : (t > 1.0f ? 1.0f : t);
            w = t * t * (3.0f - 2.0f * t);
            dw = 6.0f * t * (1.0f - t) / band;
        }
        for (int l = 0; l < L; l++) {
            const long at = r * L + l, s_at = i * L + l;
            if (far) { /* beyond the band: the spheres' answer alone */
                d[at] = s_d[s_at];
                if (dd_dq)
                    for (int j = 0; j < m; j++) dd_dq[at * m + j] = s_dq[s_at * m + j];
                if (dd_dp)
                    for (int k = 0; k < 3; k++) dd_dp[at * 3 + k] = s_dx[s_at * 3 + k];
                continue;
            }
            const float b = d[at];
            const float hypot = sqrtf(ar * ar + b * b);
            const int sure = b >= 0.0f;
            const float e = sure ? hypot : ar + b;
            const float by_b = sure ? b / hypot : 1.0f;
            const float by_a = sure ? ar / hypot : 1.0f;
            d[at] = s_d ? e + w * (s_d[s_at] - e) : e;
            if (dd_dq)
                for (int j = 0; j < m; j++) {
                    const float g = dd_dq[at * m + j] * by_b;
                    dd_dq[at * m + j] = s_d ? g + w * (s_dq[s_at * m + j] - g) : g;
                }
            if (dd_dp) {
                const float slope = s_d ? (s_d[s_at] - e) * dw : 0.0f;
                for (int k = 0; k < 3; k++) {
                    const float g = by_b * dd_dp[at * 3 + k] * free_axis[k] + by_a * delta[k] / ar;
                    dd_dp[at * 3 + k] = s_d ? g + w * (s_dx[s_at * 3 + k] - g) + slope * (delta[k] / ar) : g;
                }
            }
        }
    }
}
