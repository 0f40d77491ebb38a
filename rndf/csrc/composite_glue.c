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

#define RNDF_GLUE_ABI 2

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
            const double value = row_q[column[s]];
            for (int i = 0; i < 3; i++) {
                axes[s][i] = pose[4 * i + 2];
                origins[s][i] = pose[4 * i + 3];
            }
            if (prismatic[s]) {
                for (int i = 0; i < 3; i++) pose[4 * i + 3] += value * pose[4 * i + 2];
            } else {
                const double c = cos(value), sn = sin(value);
                for (int i = 0; i < 3; i++) {
                    const double x = pose[4 * i], y = pose[4 * i + 1];
                    pose[4 * i] = c * x + sn * y;
                    pose[4 * i + 1] = c * y - sn * x;
                }
            }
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
