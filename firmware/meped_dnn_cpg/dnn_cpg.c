/* See dnn_cpg.h. The same file builds for the ATmega2560 (avr-gcc) and for the host (cc, ctypes). */
#include "dnn_cpg.h"

#include <math.h>
#include <string.h>

/* Row pairs of a layer are stored interleaved, w0[0], w1[0], w0[1], w1[1], ... (an odd last row on
 * its own), so each activation is loaded once for two rows: acc[0..1] += sum_j w_r[j] x[j], n >= 1,
 * w in flash. On the AVR the loops are hand-written (avr-gcc's widening multiply-accumulate costs
 * about 66 cycles per term): int8 weights about 20.5 cycles per term (two hardware multiplies),
 * int16 weights about 31.5 (four). */
__attribute__((noinline)) static void dot2_i8(const int8_t *w, const int16_t *x, uint8_t n, int32_t *acc) {
#ifdef __AVR__
    int32_t a0 = acc[0], a1 = acc[1];
    uint8_t zero = 0, w0, w1, xl, xh;
    __asm__ volatile(
        "1:\n\t"
        "lpm %[w0], Z+\n\t"
        "lpm %[w1], Z+\n\t"
        "ld %[xl], X+\n\t"
        "ld %[xh], X+\n\t"
        "mulsu %[w0], %[xl]\n\t" /* w * x_lo: signed 16-bit at byte 0; C = its sign */
        "sbc %C[a0], %[zero]\n\t"
        "sbc %D[a0], %[zero]\n\t"
        "add %A[a0], r0\n\t"
        "adc %B[a0], r1\n\t"
        "adc %C[a0], %[zero]\n\t"
        "adc %D[a0], %[zero]\n\t"
        "muls %[w0], %[xh]\n\t" /* w * x_hi: signed 16-bit at byte 1 */
        "sbc %D[a0], %[zero]\n\t"
        "add %B[a0], r0\n\t"
        "adc %C[a0], r1\n\t"
        "adc %D[a0], %[zero]\n\t"
        "mulsu %[w1], %[xl]\n\t"
        "sbc %C[a1], %[zero]\n\t"
        "sbc %D[a1], %[zero]\n\t"
        "add %A[a1], r0\n\t"
        "adc %B[a1], r1\n\t"
        "adc %C[a1], %[zero]\n\t"
        "adc %D[a1], %[zero]\n\t"
        "muls %[w1], %[xh]\n\t"
        "sbc %D[a1], %[zero]\n\t"
        "add %B[a1], r0\n\t"
        "adc %C[a1], r1\n\t"
        "adc %D[a1], %[zero]\n\t"
        "dec %[n]\n\t"
        "brne 1b\n\t"
        "clr __zero_reg__\n\t"
        : [a0] "+r"(a0), [a1] "+r"(a1), [n] "+r"(n), [w0] "=&a"(w0), [w1] "=&a"(w1), [xl] "=&a"(xl),
          [xh] "=&a"(xh), "+z"(w), "+x"(x)
        : [zero] "r"(zero)
        : "r0", "memory");
    acc[0] = a0;
    acc[1] = a1;
#else
    for (uint8_t j = 0; j < n; ++j) {
        acc[0] += (int32_t)w[2 * j] * (int32_t)x[j];
        acc[1] += (int32_t)w[2 * j + 1] * (int32_t)x[j];
    }
#endif
}

__attribute__((noinline)) static void dot2_i16(const int16_t *w, const int16_t *x, uint8_t n, int32_t *acc) {
#ifdef __AVR__
    int32_t a0 = acc[0], a1 = acc[1];
    uint8_t zero = 0, l0, h0, l1, h1, xl, xh;
    __asm__ volatile(
        "1:\n\t"
        "lpm %[l0], Z+\n\t"
        "lpm %[h0], Z+\n\t"
        "lpm %[l1], Z+\n\t"
        "lpm %[h1], Z+\n\t"
        "ld %[xl], X+\n\t"
        "ld %[xh], X+\n\t"
        "mul %[l0], %[xl]\n\t" /* unsigned, byte 0 */
        "add %A[a0], r0\n\t"
        "adc %B[a0], r1\n\t"
        "adc %C[a0], %[zero]\n\t"
        "adc %D[a0], %[zero]\n\t"
        "mulsu %[h0], %[xl]\n\t" /* signed, byte 1; C = its sign */
        "sbc %D[a0], %[zero]\n\t"
        "add %B[a0], r0\n\t"
        "adc %C[a0], r1\n\t"
        "adc %D[a0], %[zero]\n\t"
        "mulsu %[xh], %[l0]\n\t" /* signed, byte 1 */
        "sbc %D[a0], %[zero]\n\t"
        "add %B[a0], r0\n\t"
        "adc %C[a0], r1\n\t"
        "adc %D[a0], %[zero]\n\t"
        "muls %[h0], %[xh]\n\t" /* signed, byte 2 */
        "add %C[a0], r0\n\t"
        "adc %D[a0], r1\n\t"
        "mul %[l1], %[xl]\n\t"
        "add %A[a1], r0\n\t"
        "adc %B[a1], r1\n\t"
        "adc %C[a1], %[zero]\n\t"
        "adc %D[a1], %[zero]\n\t"
        "mulsu %[h1], %[xl]\n\t"
        "sbc %D[a1], %[zero]\n\t"
        "add %B[a1], r0\n\t"
        "adc %C[a1], r1\n\t"
        "adc %D[a1], %[zero]\n\t"
        "mulsu %[xh], %[l1]\n\t"
        "sbc %D[a1], %[zero]\n\t"
        "add %B[a1], r0\n\t"
        "adc %C[a1], r1\n\t"
        "adc %D[a1], %[zero]\n\t"
        "muls %[h1], %[xh]\n\t"
        "add %C[a1], r0\n\t"
        "adc %D[a1], r1\n\t"
        "dec %[n]\n\t"
        "brne 1b\n\t"
        "clr __zero_reg__\n\t"
        : [a0] "+r"(a0), [a1] "+r"(a1), [n] "+r"(n), [l0] "=&a"(l0), [h0] "=&a"(h0), [l1] "=&a"(l1),
          [h1] "=&a"(h1), [xl] "=&a"(xl), [xh] "=&a"(xh), "+z"(w), "+x"(x)
        : [zero] "r"(zero)
        : "r0", "memory");
    acc[0] = a0;
    acc[1] = a1;
#else
    for (uint8_t j = 0; j < n; ++j) {
        acc[0] += (int32_t)w[2 * j] * (int32_t)x[j];
        acc[1] += (int32_t)w[2 * j + 1] * (int32_t)x[j];
    }
#endif
}

/* The odd last row of a layer: acc + sum_j w[j] x[j] (plain C: one row per layer at most). */
static int32_t dot1(const void *w, uint8_t bits, const int16_t *x, uint8_t n, int32_t acc) {
    for (uint8_t j = 0; j < n; ++j) {
        int32_t wj = bits == 8 ? DNN_PGM_I8((const int8_t *)w + j) : DNN_PGM_I16((const int16_t *)w + j);
        acc += wj * (int32_t)x[j];
    }
    return acc;
}

static int16_t sat16(int32_t v) {
    return v > 32767 ? 32767 : (v < -32768 ? -32768 : (int16_t)v);
}

/* v >> s (arithmetic) for 0 <= s < 32, by whole bytes first: avr-gcc shifts by a variable count
 * one bit per loop turn, 4-6 cycles per bit on 32 bits. */
static int32_t sar32(int32_t v, uint8_t s) {
    if (s >= 16) {
        v >>= 16;
        s = (uint8_t)(s - 16);
    }
    if (s >= 8) {
        v >>= 8;
        s = (uint8_t)(s - 8);
    }
    while (s--) {
        v >>= 1;
    }
    return v;
}

/* v / 2^s rounded half up (s > 0), v * 2^-s saturated (s < 0). */
static int32_t shift_round(int32_t v, int8_t s) {
    if (s > 0) {
        return (sar32(v, (uint8_t)(s - 1)) + 1) >> 1;
    }
    if (s < 0) {
        int32_t lim = INT32_MAX >> -s;
        return v > lim ? INT32_MAX : (v < -lim ? -INT32_MAX : v * ((int32_t)1 << -s));
    }
    return v;
}

static int16_t float_to_q(float v, float mult) {
    float q = v * mult;
    if (q >= 32767.0f) return 32767;
    if (q <= -32768.0f) return -32768;
    return (int16_t)(q >= 0.0f ? (int32_t)(q + 0.5f) : -(int32_t)(0.5f - q)); /* round half away */
}

/* f(|x|) in Q14 from a 257-entry table of f on [0, 8] (step 1/32), x = acc / 2^facc, linear
 * interpolation on 8 fraction bits (|x| truncated to 1/8192 first); |x| >= 8 gives the last entry. */
static int16_t lut_q14(const int16_t *table, int32_t acc, int8_t facc) {
    int32_t a = acc < 0 ? -acc : acc;
    if (facc > 13) {
        a = sar32(a, (uint8_t)(facc - 13));
    } else if (facc < 13) {
        uint8_t s = (uint8_t)(13 - facc);
        a = a >= (int32_t)(0x10000L >> s) ? 0x10000L : a << s;
    }
    if (a >= 0x10000L) {
        return DNN_PGM_I16(table + 256);
    }
    uint16_t q = (uint16_t)a;
    const int16_t *t = table + (q >> 8);
    int16_t t0 = DNN_PGM_I16(t), d = (int16_t)(DNN_PGM_I16(t + 1) - t0);
    return (int16_t)(t0 + (int16_t)(((int32_t)d * (uint8_t)q + 128) >> 8));
}

/* One fixed-point layer (descriptor in flash); bias_ram overrides the flash bias when not NULL. */
static void run_qlayer(const dnn_qlayer_t *desc, const int32_t *bias_ram, const int16_t *x, int16_t *y,
                       int32_t *y32) {
    dnn_qlayer_t L;
    DNN_PGM_COPY(&L, desc, sizeof(L));
    const uint8_t *w = (const uint8_t *)L.w;
    uint16_t row_bytes = (uint16_t)L.cols * (L.bits / 8);
    int32_t acc[2];
    for (uint8_t i = 0; i < L.rows; ++i) {
        uint8_t pair = (uint8_t)(i & 1);
        if (!pair) {
            for (uint8_t r = 0; r < 2 && i + r < L.rows; ++r) {
                acc[r] = bias_ram ? bias_ram[i + r] : (L.b ? DNN_PGM_I32(L.b + i + r) : 0);
            }
            if (i + 1 < L.rows) {
                if (L.bits == 8) {
                    dot2_i8((const int8_t *)w, x, L.cols, acc);
                } else {
                    dot2_i16((const int16_t *)w, x, L.cols, acc);
                }
                w += 2 * row_bytes;
            } else {
                acc[0] = dot1(w, L.bits, x, L.cols, acc[0]);
            }
        }
        int32_t a = acc[pair];
        int8_t fa = DNN_PGM_I8(L.facc + i);
        if (L.act == DNN_ACT_RAW) {
            y32[i] = a;
        } else if (L.act == DNN_ACT_TANH) {
            int16_t t = lut_q14(DNN_CPG_TANH_LUT, a, fa);
            y[i] = a < 0 ? (int16_t)-t : t;
        } else if (L.act == DNN_ACT_ELU && a < 0) {
            int16_t e = lut_q14(DNN_CPG_EXPM1_LUT, a, fa); /* expm1(-|x|), Q14 */
            y[i] = (int16_t)shift_round(e, (int8_t)(14 - L.out_frac));
        } else {
            y[i] = sat16(shift_round(a, (int8_t)(fa - L.out_frac)));
        }
    }
}

static int16_t buf_a[DNN_CPG_MAX_WIDTH], buf_b[DNN_CPG_MAX_WIDTH];
static int16_t c1_in[DNN_CPG_C1_COLS]; /* [x_1..x_n, y_1..y_n, robot embedding] */

void dnn_cpg_reset(dnn_cpg_t *s) {
    s->started = 0;
    memset(s->z, 0, sizeof(s->z));
}

uint16_t dnn_cpg_sizeof(void) { return (uint16_t)sizeof(dnn_cpg_t); }

void dnn_cpg_set_command(dnn_cpg_t *s, const float *cmd) {
    if (s->have_cmd && memcmp(s->cmd, cmd, sizeof(s->cmd)) == 0) {
        return;
    }
    memcpy(s->cmd, cmd, sizeof(s->cmd));
    s->have_cmd = 1;
    float a[DNN_CPG_MAX_FWIDTH], b[DNN_CPG_MAX_FWIDTH];
    for (uint8_t j = 0; j < DNN_CPG_MOTION_DIM; ++j) {
        a[j] = cmd[j] / DNN_PGM_FLOAT(DNN_CPG_MOTION_SCALE + j);
    }
    float *x = a, *y = b;
    for (uint8_t l = 0; l < DNN_CPG_N_MOTION_LAYERS; ++l) {
        dnn_flayer_t L;
        DNN_PGM_COPY(&L, DNN_CPG_MOTION + l, sizeof(L));
        for (uint8_t i = 0; i < L.rows; ++i) {
            float acc = 0.0f;
            for (uint8_t j = 0; j < L.cols; ++j) {
                acc += DNN_PGM_FLOAT(L.w + (uint16_t)i * L.cols + j) * x[j];
            }
            acc += DNN_PGM_FLOAT(L.b + i);
            y[i] = (L.elu && acc < 0.0f) ? expf(acc) - 1.0f : acc;
        }
        float *t = x;
        x = y;
        y = t;
    }
    /* x: [omega0 logit, mu logit, motion embedding] (the head's output) */
    s->omega0 = DNN_CPG_OMEGA_LOW + DNN_CPG_OMEGA_SPAN / (1.0f + expf(-x[0]));
    s->mu = DNN_CPG_MU_LOW + DNN_CPG_MU_SPAN / (1.0f + expf(-x[1]));
    s->decay = expf(-2.0f * s->mu * DNN_CPG_DT);
    s->growth = (1.0f - s->decay) / s->mu;
    for (uint8_t k = 0; k < DNN_CPG_N_OSC; ++k) {
        float angle = (s->omega0 * (float)(k + 1)) * DNN_CPG_DT;
        s->rot_c[k] = cosf(angle);
        s->rot_s[k] = sinf(angle);
    }
    int16_t memb[DNN_CPG_MOTION_EMB];
    for (uint8_t j = 0; j < DNN_CPG_MOTION_EMB; ++j) {
        memb[j] = float_to_q(x[2 + j], DNN_CPG_MEMB_MULT);
    }
    /* The motion embedding's term of the first complex layer, then its own bias, in its formats. */
    run_qlayer(&DNN_CPG_C1M, NULL, memb, NULL, s->c1_bias);
    for (uint8_t i = 0; i < DNN_CPG_C1_ROWS; ++i) {
        int8_t shift = (int8_t)(DNN_PGM_I8(DNN_CPG_C1M_FACC + i) - DNN_PGM_I8(DNN_CPG_C1_FACC + i));
        s->c1_bias[i] = DNN_PGM_I32(DNN_CPG_C1_B + i) + shift_round(s->c1_bias[i], shift);
    }
}

void dnn_cpg_step(dnn_cpg_t *s, const float *obs, int16_t *target_q) {
    /* Exact Hopf step (meped_rl.modules.hopf.hopf_exact_step), from the on-cycle state at a start. */
    if (!s->started) {
        float r = sqrtf(s->mu);
        for (uint8_t k = 0; k < DNN_CPG_N_OSC; ++k) {
            s->z[k][0] = r;
            s->z[k][1] = 0.0f;
        }
        s->started = 1;
    }
    /* Every harmonic obeys the same radial equation u' = 2u(mu - u) from the same on-cycle start, so
     * they share one radius and one scale per step (computed from the first oscillator). */
    float x0 = s->z[0][0], y0 = s->z[0][1];
    float scale = 1.0f / sqrtf(s->decay + (x0 * x0 + y0 * y0) * s->growth);
    for (uint8_t k = 0; k < DNN_CPG_N_OSC; ++k) {
        float x = s->z[k][0], y = s->z[k][1];
        float c = s->rot_c[k], sn = s->rot_s[k];
        s->z[k][0] = scale * (c * x - sn * y);
        s->z[k][1] = scale * (sn * x + c * y);
        c1_in[k] = float_to_q(s->z[k][0], DNN_CPG_Z_MULT);
        c1_in[DNN_CPG_N_OSC + k] = float_to_q(s->z[k][1], DNN_CPG_Z_MULT);
    }
    /* Robot-state encoder; its last layer writes the embedding into c1_in. */
    for (uint8_t j = 0; j < DNN_CPG_OBS_DIM; ++j) {
        buf_a[j] = float_to_q(obs[j], DNN_PGM_FLOAT(DNN_CPG_ROBOT_IN_MULT + j));
    }
    int16_t *x = buf_a, *y = buf_b;
    for (uint8_t l = 0; l < DNN_CPG_N_ROBOT_LAYERS; ++l) {
        int16_t *out = (l + 1 == DNN_CPG_N_ROBOT_LAYERS) ? c1_in + 2 * DNN_CPG_N_OSC : y;
        run_qlayer(DNN_CPG_ROBOT + l, NULL, x, out, NULL);
        int16_t *t = x;
        x = y;
        y = t;
    }
    /* Complex MLP: first layer with the per-command bias, then the rest; the last gives the targets. */
    run_qlayer(&DNN_CPG_C1, s->c1_bias, c1_in, buf_a, NULL);
    x = buf_a;
    y = buf_b;
    for (uint8_t l = 0; l < DNN_CPG_N_MAIN_LAYERS; ++l) {
        run_qlayer(DNN_CPG_MAIN + l, NULL, x, y, NULL);
        int16_t *t = x;
        x = y;
        y = t;
    }
    for (uint8_t j = 0; j < DNN_CPG_ACTION_DIM; ++j) {
#if DNN_CPG_BOUNDED
        int32_t v = DNN_PGM_I16(DNN_CPG_ACTION_CENTER_Q + j) +
                    (((int32_t)DNN_PGM_I16(DNN_CPG_ACTION_HALF_Q + j) * x[j] + 8192) >> 14);
        target_q[j] = sat16(v);
#else
        target_q[j] = x[j];
#endif
    }
}
