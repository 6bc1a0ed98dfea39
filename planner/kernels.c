/* The rollout's per-step elementwise work as single loops (planner/kernels.py builds and loads
 * this file; planner/rollout.py calls it on CPU).
 *
 * As torch ops, one LSTM cell step over (B, 4H) gates is about ten passes over memory (the bf16
 * gates' cast to fp32, the sigmoid, tanh as 2 sigmoid(2x) - 1, the cell update, tanh(c), the
 * output gate, the cast of h back into the row buffer); here it is one pass that reads the
 * gates and the cell once and writes the cell and h once, the arithmetic in fp32 registers.
 * Rows are split over the OpenMP threads of the runtime torch itself runs on (kernels.py
 * links this file against the libgomp torch loaded), so torch.set_num_threads holds for it.
 *
 * Gate layout as planner/rollout.py builds it: (i, f, o, g), the g pre-activations doubled, so
 * tanh(x_g) = 2 sigmoid(2 x_g) - 1 reads 2 sigmoid(gate_g) - 1.
 */
#include <stdint.h>
#include <string.h>

/* The reduction's and the polynomial's constants, and exp(r) for |r| <= ln2 / 2, shared with
 * exp_neg8 below: the same lines for a float and for a vector of them. */
#define EXP_BOUND 29.0f
#define LOG2E 1.44269504088896341f
#define LN2_HI 0.693359375f     /* ln2 split in two for precision: ln2 = LN2_HI - LN2_LO */
#define LN2_LO 2.12194440e-4f
#define EXP_OF_REDUCED(r)                                                                          \
    ((((((1.9875691500e-4f * (r) + 1.3981999507e-3f) * (r) + 8.3334519073e-3f) * (r) + 4.1665795894e-2f) \
        * (r) + 1.6666665459e-1f) * (r) + 5.0000001201e-1f) * (r) * (r) + (r) + 1.0f)

/* exp(-x) for x clamped to [-29, 29], |relative error| < 2e-7: -x = n ln2 + r with |r| <= ln2 / 2,
 * exp(r) by Cephes' degree-6 polynomial, 2^n built in the exponent bits. Plain arithmetic, so
 * that the compiler vectorises the loops that call it; NaN stays NaN. The clamp keeps a product
 * of three (1 + exp(-x)) finite (cell_update); it moves sigmoid(x) by under 3e-13 and tanh by
 * under 1e-12. */
static inline float exp_neg(float x) {
    x = x > EXP_BOUND ? EXP_BOUND : x;
    x = x < -EXP_BOUND ? -EXP_BOUND : x;
    x = -x;
    float n = __builtin_floorf(x * LOG2E + 0.5f);
    float r = x - n * LN2_HI + n * LN2_LO;
    float p = EXP_OF_REDUCED(r);
    n = n < 64.0f ? n : 64.0f;  /* NaN x: a finite n (p stays NaN); fminf would not vectorise */
    int32_t bits = ((int32_t)n + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

static inline float bf16_to_float(uint16_t v) {
    uint32_t u = (uint32_t)v << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static inline uint16_t float_to_bf16(float f) {  /* round to nearest even, as torch casts */
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    uint16_t rounded = (uint16_t)((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
    return f != f ? (uint16_t)0x7FC0 : rounded;
}

/* c_t = f c_{t-1} + i g and h_t = o tanh(c_t), per element; returns h_t. With
 * sigmoid(x) = 1 / (1 + e^-x) and tanh(x_g) = 2 sigmoid(gate_g) - 1 = (1 - e^-gate_g) / (1 + e^-gate_g),
 * each over one denominator: two divisions instead of five (a division costs several times an
 * add here, and five of them were a third of the loop). */
static inline float cell_update(float gate_i, float gate_f, float gate_o, float gate_g, float *c) {
    float den_i = 1.0f + exp_neg(gate_i), den_f = 1.0f + exp_neg(gate_f);
    float e_g = exp_neg(gate_g), den_g = 1.0f + e_g;
    /* c f + i g = c / den_f + (1 - e_g) / (den_i den_g) */
    float c_t = (*c * den_i * den_g + (1.0f - e_g) * den_f) / (den_f * den_i * den_g);
    *c = c_t;
    float e_c = exp_neg(2.0f * c_t);  /* tanh(c_t) = (1 - e_c) / (1 + e_c) */
    return (1.0f - e_c) / ((1.0f + exp_neg(gate_o)) * (1.0f + e_c));
}

/* A row's result also into the copies the caller keeps contiguous for oneDNN (whose linear
 * copies a strided input first): `to` NULL for none, its row stride in bytes. */
static inline void copy_row(void *to, int64_t stride_bytes, int64_t r, const void *from, size_t bytes) {
    if (to)
        memcpy((char *)to + r * stride_bytes, from, bytes);
}

static inline float float_to_float(float f) { return f; }

/* ------------------------------------------------------------------ fp32 in explicit vectors
 * The fp32 cell and prior rows in eight-lane vectors (GCC's and Clang's vector extensions; one
 * AVX register, two NEON ones), the scalar loops below taking the last hidden % 8 columns and
 * the bf16 rows. Written out because GCC compiles the clamps of the scalar exp_neg, inside the
 * vectorised loop, into compares and blends that carry exp_neg's value at the clamp bounds (about
 * eight more instructions an exp, by its assembly): here they are one min and one max, and n = round(t) comes from the
 * shifter 1.5 x 2^23 (an add and a subtract, its integer in the low mantissa bits) instead of a
 * round and a conversion. The same polynomial; equal results to the bit in every whole-plan A/B
 * (a tie in the rounding of n may move a result by an ulp). One fp32 cell
 * step over (2048, 4 x 256) gates ran 1.17x faster than the scalar loop on one thread and 1.27x
 * on two (medians of 300 interleaved calls, AVX2 VM, 2026-12-21). */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"  /* without AVX: a note that v8's calling convention changed in GCC 4.6 */
#endif
typedef float v8 __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));

static inline v8 splat(float f) { return (v8){f, f, f, f, f, f, f, f}; }
static inline v8 load8(const float *p) { v8 v; memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }

/* a < b ? a : b and a > b ? a : b per lane, b where either is NaN (x86's minps and maxps: with
 * the bound as a, a NaN x passes through) */
static inline v8 min8(v8 a, v8 b) {
#if defined(__AVX__)
    return __builtin_ia32_minps256(a, b);
#else
    v8i less = a < b;
    return (v8)((less & (v8i)a) | (~less & (v8i)b));
#endif
}

static inline v8 max8(v8 a, v8 b) {
#if defined(__AVX__)
    return __builtin_ia32_maxps256(a, b);
#else
    v8i more = a > b;
    return (v8)((more & (v8i)a) | (~more & (v8i)b));
#endif
}

/* exp_neg, eight lanes at a time */
static inline v8 exp_neg8(v8 x) {
    const v8 shifter = splat(12582912.0f);  /* 1.5 x 2^23 */
    x = max8(splat(-EXP_BOUND), min8(splat(EXP_BOUND), x));
    v8 shifted = x * splat(-LOG2E) + shifter;
    v8 n = shifted - shifter;
    v8 r = -x - n * splat(LN2_HI) + n * splat(LN2_LO);
    v8 p = EXP_OF_REDUCED(r);
    /* 2^n: the low bits of `shifted` hold n (two's complement); the shift drops the rest */
    return p * (v8)(((v8i)shifted + 127) << 23);
}

/* cell_update for eight units: the pre-activations (their biases added), c in place; returns h. */
static inline v8 cell8(v8 gate_i, v8 gate_f, v8 gate_o, v8 gate_g, float *restrict c) {
    const v8 one = splat(1.0f);
    v8 den_i = one + exp_neg8(gate_i), den_f = one + exp_neg8(gate_f), den_o = one + exp_neg8(gate_o);
    v8 e_g = exp_neg8(gate_g), den_g = one + e_g;
    v8 c_t = (load8(c) * den_i * den_g + (one - e_g) * den_f) / (den_f * den_i * den_g);
    store8(c, c_t);
    v8 e_c = exp_neg8(splat(2.0f) * c_t);
    return (one - e_c) / (den_o * (one + e_c));
}

/* cell_update over the columns [0, hidden - hidden % 8) of one fp32 row; returns where it stopped. */
static inline int64_t cell_vectors_fp32(const float *restrict g, const float *restrict b, float *restrict c,
                                        float *restrict out, int64_t hidden) {
    int64_t j = 0;
    for (; j + 8 <= hidden; j += 8)
        store8(out + j, cell8(load8(g + j) + load8(b + j), load8(g + hidden + j) + load8(b + hidden + j),
                              load8(g + 2 * hidden + j) + load8(b + 2 * hidden + j),
                              load8(g + 3 * hidden + j) + load8(b + 3 * hidden + j), c + j));
    return j;
}

/* The prior's sample over the columns [0, latent - latent % 8) of one fp32 row; returns where it stopped. */
static inline int64_t prior_vectors_fp32(const float *restrict p, const float *restrict b, const float *restrict e,
                                         float *restrict z, float *restrict out, int64_t latent, float clamp) {
    int64_t j = 0;
    for (; j + 8 <= latent; j += 8) {
        v8 log_var = max8(splat(-clamp), min8(splat(clamp), load8(p + latent + j) + load8(b + latent + j)));
        v8 z_t = load8(p + j) + load8(b + j) + exp_neg8(splat(-0.5f) * log_var) * load8(e + j);
        store8(z + j, z_t);
        store8(out + j, z_t);
    }
    return j;
}

/* bf16: the scalar loops throughout */
#define cell_vectors_bf16(g, b, c, out, hidden) 0
#define prior_vectors_bf16(p, b, e, z, out, latent, clamp) 0

/* Each loop in bf16 (uint16_t storage) and in fp32, from one definition: `type` is the storage of
 * the gates, h and z, `load` and `store` convert it to and from fp32 registers. */

/* One LSTM step over `rows` rows. gates (rows, 4H), contiguous, plus bias (4H, fp32: the gates'
 * bias where their matmul left it out, else zeros: one loop, so that it vectorises); cell
 * (rows, H) fp32, contiguous, updated in place; h (rows, H) written with row stride h_stride (the
 * row buffer's h part), and into copy0 and copy1 (row strides in bytes; NULL: none). */
#define DEFINE_LSTM_CELL(suffix, type, load, store)                                                  \
    /* One row, its pointers restrict-qualified parameters (so is the prior's sample): inside the \
     * OpenMP loop's outlined body the compiler could not tell the bias from the fp32 row written, \
     * and did not vectorise the loop. */                                                          \
    static inline void cell_row_##suffix(const type *restrict g, const float *restrict b, float *restrict c, \
                                         type *restrict out, int64_t hidden) {                         \
        for (int64_t j = cell_vectors_##suffix(g, b, c, out, hidden); j < hidden; j++)                  \
            out[j] = store(cell_update(load(g[j]) + b[j], load(g[hidden + j]) + b[hidden + j],          \
                                       load(g[2 * hidden + j]) + b[2 * hidden + j],                    \
                                       load(g[3 * hidden + j]) + b[3 * hidden + j], &c[j]));           \
    }                                                                                                  \
    void zforce_lstm_cell_##suffix(const type *restrict gates, const float *restrict bias,            \
                                   float *restrict cell, type *restrict h,                             \
                                   int64_t rows, int64_t hidden, int64_t h_stride,                     \
                                   void *copy0, int64_t copy0_stride, void *copy1, int64_t copy1_stride) { \
        _Pragma("omp parallel for schedule(static) if (rows * hidden >= 32768)")                       \
        for (int64_t r = 0; r < rows; r++) {                                                           \
            const type *g = gates + r * 4 * hidden;                                                    \
            float *c = cell + r * hidden;                                                              \
            type *out = h + r * h_stride;                                                              \
            cell_row_##suffix(g, bias, c, out, hidden);                                                \
            copy_row(copy0, copy0_stride, r, out, hidden * sizeof *out);                               \
            copy_row(copy1, copy1_stride, r, out, hidden * sizeof *out);                               \
        }                                                                                              \
    }

/* z_t = mean + exp(log_var / 2) eps_t from the prior's output layer, log_var clamped to
 * [-clamp, clamp] (as common/recurrence.py): prior (rows, 2Z) = [mean, log_var], contiguous,
 * plus bias (2Z, fp32: the layer's bias where its matmul left it out, else zeros); eps (rows, Z)
 * fp32 with row stride eps_stride; z (rows, Z) fp32, contiguous (the rollout's z_t); z_row
 * (rows, Z) with row stride row_stride (the row buffer's z part), and copy0 (row stride in
 * bytes; NULL: none). */
#define DEFINE_PRIOR_SAMPLE(suffix, type, load, store)                                                 \
    static inline void prior_row_##suffix(const type *restrict p, const float *restrict b,              \
                                          const float *restrict e, float *restrict z, type *restrict out, \
                                          int64_t latent, float clamp) {                                \
        for (int64_t j = prior_vectors_##suffix(p, b, e, z, out, latent, clamp); j < latent; j++) {     \
            float log_var = load(p[latent + j]) + b[latent + j];                                        \
            log_var = log_var > clamp ? clamp : log_var;                                                \
            log_var = log_var < -clamp ? -clamp : log_var;                                              \
            float z_t = load(p[j]) + b[j] + exp_neg(-0.5f * log_var) * e[j];                            \
            z[j] = z_t;                                                                                 \
            out[j] = store(z_t);                                                                        \
        }                                                                                               \
    }                                                                                                   \
    void zforce_prior_sample_##suffix(const type *restrict prior, const float *restrict bias,           \
                                      const float *restrict eps, int64_t eps_stride,                    \
                                      float *restrict z, type *restrict z_row, int64_t row_stride,       \
                                      int64_t rows, int64_t latent, float clamp, void *copy0,           \
                                      int64_t copy0_stride) {                                           \
        _Pragma("omp parallel for schedule(static) if (rows * latent >= 32768)")                        \
        for (int64_t r = 0; r < rows; r++) {                                                            \
            type *out = z_row + r * row_stride;                                                         \
            prior_row_##suffix(prior + r * 2 * latent, bias, eps + r * eps_stride, z + r * latent, out, \
                               latent, clamp);                                                          \
            copy_row(copy0, copy0_stride, r, out, latent * sizeof *out);                                \
        }                                                                                               \
    }

/* ------------------------------------------------------------------- the fp32 layers' ends
 * On the rollout's fp32 BLAS path (planner/rollout.py, FusedRollout.folded) the matmuls run bare
 * (sgemm, beta = 0) and each layer's bias, and its leaky ReLU, are applied by the loop that next
 * reads its output: the cell step and the prior's sample take a bias (above), these two the rest.
 * An addmm writes the broadcast bias into its output before the sgemm adds to it, and an
 * in-place leaky ReLU is one more pass over it. */

static inline float leaky(float v, float leak) { return v > 0.0f ? v : v * leak; }

/* y = leaky(y + bias) in place: y (rows, n) with row stride y_stride (a column block of a buffer). */
void zforce_bias_leaky_fp32(float *restrict y, int64_t y_stride, const float *restrict bias, int64_t rows,
                            int64_t n, float leak) {
#pragma omp parallel for schedule(static) if (rows * n >= 65536)
    for (int64_t r = 0; r < rows; r++) {
        float *row = y + r * y_stride;
        for (int64_t j = 0; j < n; j++)
            row[j] = leaky(row[j] + bias[j], leak);
    }
}

/* Four outputs of two rows: y0[o + i], y1[o + i] = x0 . w_(o + i) + b2[o + i], i < count <= 4
 * (a count under 4 repeats the first output's weights in the unused lanes). Each x and w vector
 * loaded feeds two or four multiply-adds. */
static inline void head_block(const float *restrict x0, const float *restrict x1, const float *restrict w,
                              int64_t k, int64_t o, int64_t count, const float *restrict b2,
                              float *restrict y0, float *restrict y1) {
    const float *w0 = w + o * k;
    const float *w1 = w0 + (count > 1) * k, *w2 = w0 + (count > 2) * 2 * k, *w3 = w0 + (count > 3) * 3 * k;
    float a0 = 0.0f, a1 = 0.0f, a2 = 0.0f, a3 = 0.0f, c0 = 0.0f, c1 = 0.0f, c2 = 0.0f, c3 = 0.0f;
#pragma omp simd reduction(+ : a0, a1, a2, a3, c0, c1, c2, c3)
    for (int64_t j = 0; j < k; j++) {
        float u = x0[j], v = x1[j];
        a0 += u * w0[j], a1 += u * w1[j], a2 += u * w2[j], a3 += u * w3[j];
        c0 += v * w0[j], c1 += v * w1[j], c2 += v * w2[j], c3 += v * w3[j];
    }
    float a[4] = {a0, a1, a2, a3}, c[4] = {c0, c1, c2, c3};
    for (int64_t i = 0; i < count; i++)
        y0[o + i] = a[i] + b2[o + i], y1[o + i] = c[i] + b2[o + i];
}

/* A head's narrow output layer on its first layer's bare output: y = leaky(x + b1) w^T + b2.
 * x (rows, k) with row stride x_stride (the head's column block); b1 (k); w (n, k), contiguous
 * (nn.Linear's layout); b2 (n); y (rows, n) with row stride y_stride. For the heads' few outputs
 * (the action decoder's 6, the observation decoder's 17, the reward head's 1), where MKL's sgemm
 * ran the (2048, 256) x (256, 6) product at a tenth of its speed (0.9 ms, fp32, one thread,
 * 2026-12-21). Two activated rows live on the stack (kernels.py bounds k). */
void zforce_head_fp32(const float *restrict x, int64_t x_stride, const float *restrict b1, const float *restrict w,
                      const float *restrict b2, float *restrict y, int64_t y_stride, int64_t rows, int64_t k,
                      int64_t n, float leak) {
#pragma omp parallel for schedule(static) if (rows * k * n >= 262144)
    for (int64_t pair = 0; pair < (rows + 1) / 2; pair++) {
        int64_t r0 = 2 * pair, r1 = r0 + 1 < rows ? r0 + 1 : r0;  /* an odd last row pairs with itself */
        float act[2][k], spare[n];
        float *y1 = r1 == r0 ? spare : y + r1 * y_stride;          /* ... and its twin's outputs go to spare */
        for (int64_t j = 0; j < k; j++) {
            act[0][j] = leaky(x[r0 * x_stride + j] + b1[j], leak);
            act[1][j] = leaky(x[r1 * x_stride + j] + b1[j], leak);
        }
        for (int64_t o = 0; o < n; o += 4)
            head_block(act[0], act[1], w, k, o, n - o < 4 ? n - o : 4, b2, y + r0 * y_stride, y1);
    }
}

DEFINE_LSTM_CELL(bf16, uint16_t, bf16_to_float, float_to_bf16)
DEFINE_LSTM_CELL(fp32, float, float_to_float, float_to_float)
DEFINE_PRIOR_SAMPLE(bf16, uint16_t, bf16_to_float, float_to_bf16)
DEFINE_PRIOR_SAMPLE(fp32, float, float_to_float, float_to_float)

/* ------------------------------------------------------------------------------ the noise
 * Standard normal draws for the planner's candidates: Philox4x32-10 (Salmon et al., "Parallel
 * random numbers: as easy as 1, 2, 3", SC 2011; the generator torch uses on CUDA), a counter-
 * based generator, so that every block of four draws is computed from its index alone and the
 * loop vectorises and splits over threads; the uniforms to normals by Box-Muller. torch.randn
 * on CPU draws from one serial Mersenne Twister: 15-22 ms of a plan's 2.6 M draws. */
#define PHILOX_M0 0xD2511F53u
#define PHILOX_M1 0xCD9E8D57u
#define PHILOX_W0 0x9E3779B9u
#define PHILOX_W1 0xBB67AE85u

static inline void philox4x32_10(uint32_t *x0, uint32_t *x1, uint32_t *x2, uint32_t *x3, uint32_t k0, uint32_t k1) {
    for (int round = 0; round < 10; round++) {
        uint64_t p0 = (uint64_t)PHILOX_M0 * *x0, p1 = (uint64_t)PHILOX_M1 * *x2;
        uint32_t y0 = (uint32_t)(p1 >> 32) ^ *x1 ^ k0, y1 = (uint32_t)p1;
        uint32_t y2 = (uint32_t)(p0 >> 32) ^ *x3 ^ k1, y3 = (uint32_t)p0;
        *x0 = y0, *x1 = y1, *x2 = y2, *x3 = y3;
        k0 += PHILOX_W0, k1 += PHILOX_W1;
    }
}

/* For the known-answer test (tests/test_kernels.py): one block. */
void zforce_philox4x32_10(const uint32_t *counter, const uint32_t *key, uint32_t *out) {
    uint32_t x0 = counter[0], x1 = counter[1], x2 = counter[2], x3 = counter[3];
    philox4x32_10(&x0, &x1, &x2, &x3, key[0], key[1]);
    out[0] = x0, out[1] = x1, out[2] = x2, out[3] = x3;
}

/* log(x) for 0 < x < 1 normal (Cephes' logf: x = m 2^e, m in [sqrt(1/2), sqrt 2), degree-9 polynomial). */
static inline float log_unit(float x) {
    uint32_t bits;
    memcpy(&bits, &x, sizeof bits);
    int32_t e = (int32_t)(bits >> 23) - 126;  /* x = m 2^e, m in [1/2, 1) */
    bits = (bits & 0x007FFFFFu) | 0x3F000000u;
    float m;
    memcpy(&m, &bits, sizeof m);
    int32_t small = m < 0.707106781186547524f;
    e -= small;
    m = small ? m + m : m;
    float f = m - 1.0f, z = f * f, y = 7.0376836292e-2f;
    y = y * f - 1.1514610310e-1f;
    y = y * f + 1.1676998740e-1f;
    y = y * f - 1.2420140846e-1f;
    y = y * f + 1.4249322787e-1f;
    y = y * f - 1.6668057665e-1f;
    y = y * f + 2.0000714765e-1f;
    y = y * f - 2.4999993993e-1f;
    y = y * f + 3.3333331174e-1f;
    y = y * f * z - 2.12194440e-4f * (float)e - 0.5f * z;
    return f + y + 0.693359375f * (float)e;
}

/* Two independent normals from two 32-bit words: radius sqrt(-2 log u) from the first; the
 * angle from the second, uniform on the circle as a quadrant (its top two bits) plus an angle
 * in [-pi/4, pi/4] (the next 22), where Cephes' sin and cos polynomials hold to 1e-7. */
static inline void box_muller(uint32_t a, uint32_t b, float *z0, float *z1) {
    float u = ((float)(int32_t)(a >> 8) + 0.5f) * 0x1p-24f;  /* (0, 1) */
    float radius = __builtin_sqrtf(-2.0f * log_unit(u));
    float x = (((float)(int32_t)((b >> 8) & 0x3FFFFFu) + 0.5f) * 0x1p-22f - 0.5f) * 1.57079632679489662f;
    float z = x * x;
    float s = ((-1.9515295891e-4f * z + 8.3321608736e-3f) * z - 1.6666654611e-1f) * z * x + x;
    float c = ((2.443315711809948e-5f * z - 1.388731625493765e-3f) * z + 4.166664568298827e-2f) * z * z
              - 0.5f * z + 1.0f;
    uint32_t quadrant = b >> 30;  /* (c, s) turned by quadrant x 90 degrees */
    float cos_t = quadrant & 1u ? -s : c, sin_t = quadrant & 1u ? c : s;
    cos_t = quadrant & 2u ? -cos_t : cos_t;
    sin_t = quadrant & 2u ? -sin_t : sin_t;
    *z0 = radius * cos_t, *z1 = radius * sin_t;
}

/* out[0..n) standard normal draws from (seed, the draws' block indices): block i (counter
 * (i, 0, 0, 0), key = seed) gives out[i], out[q + i], out[2q + i], out[3q + i], q = n / 4;
 * the last n - 4q draws come from block q. Any thread count gives the same draws. */
void zforce_normal(float *restrict out, int64_t n, uint64_t seed) {
    int64_t q = n / 4;
    uint32_t k0 = (uint32_t)seed, k1 = (uint32_t)(seed >> 32);
#pragma omp parallel for schedule(static) if (n >= 65536)
    for (int64_t i = 0; i < q; i++) {
        uint32_t x0 = (uint32_t)i, x1 = (uint32_t)((uint64_t)i >> 32), x2 = 0, x3 = 0;
        philox4x32_10(&x0, &x1, &x2, &x3, k0, k1);
        float z0, z1, z2, z3;
        box_muller(x0, x1, &z0, &z1);
        box_muller(x2, x3, &z2, &z3);
        out[i] = z0, out[q + i] = z1, out[2 * q + i] = z2, out[3 * q + i] = z3;
    }
    if (n > 4 * q) {
        uint32_t x0 = (uint32_t)q, x1 = (uint32_t)((uint64_t)q >> 32), x2 = 0, x3 = 0;
        philox4x32_10(&x0, &x1, &x2, &x3, k0, k1);
        float tail[4];
        box_muller(x0, x1, &tail[0], &tail[1]);
        box_muller(x2, x3, &tail[2], &tail[3]);
        for (int64_t j = 0; j < n - 4 * q; j++)
            out[4 * q + j] = tail[j];
    }
}
