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

#include <string.h>

#define RNDF_GLUE_ABI 1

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
            float *row = dd_dq + out * m;
            memset(row, 0, (size_t)m * sizeof(float));
            if (mc) memcpy(row + joint0, dq_c + in * mc, (size_t)mc * sizeof(float));
            if (mv && dp_c)
                for (int a = 0; a < ma; a++)
                    row[a] = -(g[0] * mv[a] + g[1] * mv[ma + a] + g[2] * mv[2 * ma + a]);
        }
    }
}
