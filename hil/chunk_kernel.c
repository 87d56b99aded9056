/* The chunk policy's forward pass for one observation, in C (hil/chunk_native.py builds and
 * loads it; hil/chunk_inference.py prepares the weights and is the reference it must equal).
 *
 * At one observation per call numpy spends most of its ~0.2 ms in per-operator overhead
 * (~60 calls on matrices of 4-5 rows); here the same arithmetic runs in one call. Every
 * matrix is row-major (in, out) as numpy's `x @ w`, and every product is written as
 * out[j] += x[i] * w[i][j] over contiguous j, which the compiler vectorizes without
 * reordering any sum's terms differently from one call to the next.
 */
#include <math.h>
#include <string.h>

/* y (T, n) = x (T, m) @ w (m, n) + b (n) */
static void linear(const float *x, int T, int m, const float *w, const float *b, int n, float *y) {
    for (int t = 0; t < T; t++) {
        float *yt = y + (long)t * n;
        memcpy(yt, b, sizeof(float) * n);
        const float *xt = x + (long)t * m;
        for (int i = 0; i < m; i++) {
            const float xi = xt[i];
            const float *wi = w + (long)i * n;
            for (int j = 0; j < n; j++) yt[j] += xi * wi[j];
        }
    }
}

/* y (T, n) = LN(x)·w + b with LN's affine part folded into (w, b): x (T, d); c: (d,) scratch */
static void normed(const float *x, int T, int d, const float *w, const float *b, int n, float *c, float *y) {
    for (int t = 0; t < T; t++) {
        const float *xt = x + (long)t * d;
        float mean = 0.0f, var = 0.0f;
        for (int i = 0; i < d; i++) mean += xt[i];
        mean *= 1.0f / d;
        for (int i = 0; i < d; i++) { c[i] = xt[i] - mean; var += c[i] * c[i]; }
        const float r = 1.0f / sqrtf(var * (1.0f / d) + 1e-5f);
        float *yt = y + (long)t * n;
        memset(yt, 0, sizeof(float) * n);
        for (int i = 0; i < d; i++) {
            const float ci = c[i];
            const float *wi = w + (long)i * n;
            for (int j = 0; j < n; j++) yt[j] += ci * wi[j];
        }
        for (int j = 0; j < n; j++) yt[j] = yt[j] * r + b[j];
    }
}

/* x (T, d) += MHA(q (T, ·), k, v (S, ·)) @ out_w + out_b; row strides qs, ks; heads h of e = d / h;
 * the queries carry attention's 1/sqrt(e) already. a: (T, d), p: (S,), y: (T, d) scratch. */
static void attend_add(float *x, const float *q, int qs, const float *k, const float *v, int ks, int T, int S,
                       int d, int h, const float *out_w, const float *out_b, float *a, float *p, float *y) {
    const int e = d / h;
    for (int t = 0; t < T; t++) {
        for (int hh = 0; hh < h; hh++) {
            const float *qt = q + (long)t * qs + hh * e;
            float mx = -INFINITY;
            for (int s = 0; s < S; s++) {
                const float *kt = k + (long)s * ks + hh * e;
                float acc = 0.0f;
                for (int i = 0; i < e; i++) acc += qt[i] * kt[i];
                p[s] = acc;
                if (acc > mx) mx = acc;
            }
            float sum = 0.0f;
            for (int s = 0; s < S; s++) { p[s] = expf(p[s] - mx); sum += p[s]; }
            float *at = a + (long)t * d + hh * e;
            memset(at, 0, sizeof(float) * e);
            for (int s = 0; s < S; s++) {
                const float ps = p[s] / sum;
                const float *vt = v + (long)s * ks + hh * e;
                for (int i = 0; i < e; i++) at[i] += ps * vt[i];
            }
        }
    }
    linear(a, T, d, out_w, out_b, d, y);
    for (long i = 0; i < (long)T * d; i++) x[i] += y[i];
}

/* dims: D, d, heads, M (memory tokens), K (chunk), A (actions), L (layers), ff, use_symlog.
 * P: mean, inv_std, enc_w1, enc_b1, enc_w2, enc_b2, kv_w, kv_b, x0 (K, d), q0 (K, d), head_w, head_b,
 * then per layer: qkv_w, qkv_b, sa_out_w, sa_out_b, q_w, q_b, ca_out_w, ca_out_b, ff1_w, ff1_b, ff2_w, ff2_b.
 * scratch: chunk_scratch_floats(dims) floats. out: (K, A). */
long chunk_scratch_floats(const int *dims) {
    const long D = dims[0], d = dims[1], M = dims[3], K = dims[4], L = dims[6], ff = dims[7];
    const long S = M > K ? M : K;
    return D + 2 * d + M * d + M * L * 2 * d + K * d * 4 + K * 3 * d + K * ff + d + S;
}

void chunk_forward(const float *obs, const float *const *P, const int *dims, float symlog, float *scratch,
                   float *out) {
    const int D = dims[0], d = dims[1], h = dims[2], M = dims[3], K = dims[4], A = dims[5], L = dims[6];
    const int ff = dims[7], use_symlog = dims[8];
    const int S = M > K ? M : K;
    float *z = scratch, *hid = z + D, *mem = hid + 2 * d, *kv = mem + M * d, *x = kv + M * L * 2 * d;
    float *qkv = x + K * d, *q = qkv + K * 3 * d, *a = q + K * d, *y = a + K * d, *ffh = y + K * d;
    float *tmp = ffh + K * ff, *p = tmp + d;  /* tmp: a LayerNorm's centred row (d,); p: attention scores */
    for (int i = 0; i < D; i++) {
        float u = (obs[i] - P[0][i]) * P[1][i];
        if (use_symlog) u = (u > 0.0f ? 1.0f : (u < 0.0f ? -1.0f : 0.0f)) * log1pf(fabsf(u) * symlog);
        else u = u < -10.0f ? -10.0f : (u > 10.0f ? 10.0f : u);
        z[i] = u;
    }
    linear(z, 1, D, P[2], P[3], 2 * d, hid);
    for (int i = 0; i < 2 * d; i++) hid[i] = hid[i] > 0.0f ? hid[i] : 0.0f;
    linear(hid, 1, 2 * d, P[4], P[5], M * d, mem);
    linear(mem, M, d, P[6], P[7], L * 2 * d, kv);
    memcpy(x, P[8], sizeof(float) * K * d);
    for (int l = 0; l < L; l++) {
        const float *const *W = P + 12 + 12 * l;
        const int kvs = L * 2 * d;
        if (l > 0) {
            normed(x, K, d, W[0], W[1], 3 * d, tmp, qkv);
            attend_add(x, qkv, 3 * d, qkv + d, qkv + 2 * d, 3 * d, K, K, d, h, W[2], W[3], a, p, y);
        }
        const float *ql = P[9];
        if (l > 0) {
            normed(x, K, d, W[4], W[5], d, tmp, q);
            ql = q;
        }
        attend_add(x, ql, d, kv + 2 * l * d, kv + 2 * l * d + d, kvs, K, M, d, h, W[6], W[7], a, p, y);
        normed(x, K, d, W[8], W[9], ff, tmp, ffh);
        for (long i = 0; i < (long)K * ff; i++) ffh[i] = ffh[i] > 0.0f ? ffh[i] : 0.0f;
        linear(ffh, K, ff, W[10], W[11], d, y);
        for (long i = 0; i < (long)K * d; i++) x[i] += y[i];
    }
    linear(x, K, d, P[10], P[11], A, out);
    for (int i = 0; i < K * A; i++) out[i] = tanhf(out[i]);
}
