/* See dnn_cpg.h. The same file builds for the ATmega2560 (avr-gcc) and for the host (cc, ctypes). */
#include "dnn_cpg.h"

#include <math.h>
#include <string.h>

#if DNN_CPG_WEIGHT_BITS == 8
typedef int8_t dnn_w_t;
#define DNN_PGM_W(p) DNN_PGM_I8(p)
#else
typedef int16_t dnn_w_t;
#define DNN_PGM_W(p) DNN_PGM_I16(p)
#endif

/* acc + sum_j w[j] x[j] for n >= 1 (w in flash). The int8 AVR path is hand-written: avr-gcc's
 * widening multiply costs about 66 cycles per term, this loop 24 (two hardware multiplies). */
static int32_t dot(const dnn_w_t *w, const int16_t *x, uint8_t n, int32_t acc) {
#if defined(__AVR__) && DNN_CPG_WEIGHT_BITS == 8
    uint8_t zero = 0, wb, xl, xh;
    __asm__ volatile(
        "1:\n\t"
        "lpm %[wb], Z+\n\t"
        "ld %[xl], X+\n\t"
        "ld %[xh], X+\n\t"
        "mulsu %[wb], %[xl]\n\t" /* w * x_lo: signed 16-bit at byte 0; C = its sign */
        "sbc %C[acc], %[zero]\n\t"
        "sbc %D[acc], %[zero]\n\t"
        "add %A[acc], r0\n\t"
        "adc %B[acc], r1\n\t"
        "adc %C[acc], %[zero]\n\t"
        "adc %D[acc], %[zero]\n\t"
        "muls %[wb], %[xh]\n\t" /* w * x_hi: signed 16-bit at byte 1 */
        "sbc %D[acc], %[zero]\n\t"
        "add %B[acc], r0\n\t"
        "adc %C[acc], r1\n\t"
        "adc %D[acc], %[zero]\n\t"
        "dec %[n]\n\t"
        "brne 1b\n\t"
        "clr __zero_reg__\n\t"
        : [acc] "+r"(acc), [n] "+r"(n), [wb] "=&a"(wb), [xl] "=&a"(xl), [xh] "=&a"(xh), "+z"(w), "+x"(x)
        : [zero] "r"(zero)
        : "r0", "memory");
    return acc;
#else
    for (uint8_t j = 0; j < n; ++j) {
        acc += (int32_t)DNN_PGM_W(w + j) * (int32_t)x[j];
    }
    return acc;
#endif
}

static int16_t sat16(int32_t v) {
    return v > 32767 ? 32767 : (v < -32768 ? -32768 : (int16_t)v);
}

/* v / 2^s rounded half up (s > 0), v * 2^-s saturated (s < 0). */
static int32_t shift_round(int32_t v, int8_t s) {
    if (s > 0) {
        return (v + ((int32_t)1 << (s - 1))) >> s;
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
    return (int16_t)lrintf(q);
}

/* f(|x|) in Q14 from a 257-entry table of f on [0, 8] (step 1/32), x = acc / 2^facc, linear
 * interpolation; |x| >= 8 gives the last entry. */
static int16_t lut_q14(const int16_t *table, int32_t acc, int8_t facc) {
    uint32_t a = acc < 0 ? (uint32_t)0 - (uint32_t)acc : (uint32_t)acc;
    if (facc > 13) {
        uint8_t s = (uint8_t)(facc - 13);
        a = (a + ((uint32_t)1 << (s - 1))) >> s;
    } else if (facc < 13) {
        uint8_t s = (uint8_t)(13 - facc);
        a = a >= (0x10000UL >> s) ? 0x10000UL : a << s;
    }
    if (a >= 0x10000UL) {
        return DNN_PGM_I16(table + 256);
    }
    uint8_t i = (uint8_t)(a >> 8), f = (uint8_t)(a & 0xFF);
    int16_t t0 = DNN_PGM_I16(table + i), t1 = DNN_PGM_I16(table + i + 1);
    return (int16_t)(t0 + (int16_t)(((int32_t)(t1 - t0) * f + 128) >> 8));
}

/* One fixed-point layer (descriptor in flash); bias_ram overrides the flash bias when not NULL. */
static void run_qlayer(const dnn_qlayer_t *desc, const int32_t *bias_ram, const int16_t *x, int16_t *y,
                       int32_t *y32) {
    dnn_qlayer_t L;
    DNN_PGM_COPY(&L, desc, sizeof(L));
    const dnn_w_t *w = (const dnn_w_t *)L.w;
    for (uint8_t i = 0; i < L.rows; ++i, w += L.cols) {
        int32_t acc = bias_ram ? bias_ram[i] : (L.b ? DNN_PGM_I32(L.b + i) : 0);
        acc = dot(w, x, L.cols, acc);
        int8_t fa = DNN_PGM_I8(L.facc + i);
        if (L.act == DNN_ACT_RAW) {
            y32[i] = acc;
        } else if (L.act == DNN_ACT_TANH) {
            int16_t t = lut_q14(DNN_CPG_TANH_LUT, acc, fa);
            y[i] = acc < 0 ? (int16_t)-t : t;
        } else if (L.act == DNN_ACT_ELU && acc < 0) {
            int16_t e = lut_q14(DNN_CPG_EXPM1_LUT, acc, fa); /* expm1(-|x|), Q14 */
            y[i] = (int16_t)shift_round(e, (int8_t)(14 - L.out_frac));
        } else {
            y[i] = sat16(shift_round(acc, (int8_t)(fa - L.out_frac)));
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
    int32_t acc[DNN_CPG_C1_ROWS];
    for (uint8_t j = 0; j < DNN_CPG_MOTION_EMB; ++j) {
        memb[j] = float_to_q(x[2 + j], DNN_CPG_MEMB_MULT);
    }
    run_qlayer(&DNN_CPG_C1M, NULL, memb, NULL, acc);
    for (uint8_t i = 0; i < DNN_CPG_C1_ROWS; ++i) {
        int8_t shift = (int8_t)(DNN_PGM_I8(DNN_CPG_C1M_FACC + i) - DNN_PGM_I8(DNN_CPG_C1_FACC + i));
        s->c1_bias[i] = DNN_PGM_I32(DNN_CPG_C1_B + i) + shift_round(acc[i], shift);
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
    for (uint8_t k = 0; k < DNN_CPG_N_OSC; ++k) {
        float x = s->z[k][0], y = s->z[k][1];
        float scale = 1.0f / sqrtf(s->decay + (x * x + y * y) * s->growth);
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
