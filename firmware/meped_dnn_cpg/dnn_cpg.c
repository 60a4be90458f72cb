/* See dnn_cpg.h. The same file builds for the ATmega2560 (avr-gcc) and for the host (cc, ctypes). */
#include "dnn_cpg.h"

#include <math.h>
#include <string.h>

/* Stage markers of the simavr harness's profile build (sim_main.c, -DDNN_CPG_PROFILE); none otherwise. */
#ifdef DNN_CPG_PROFILE
void dnn_cpg_mark(uint8_t stage);
#define MARK(stage) dnn_cpg_mark(stage)
#else
#define MARK(stage) ((void)0)
#endif

/* The multiply-accumulate kernels: a whole layer, four rows at a time, out[r] = b'_r + corr +
 * sum_j W'_rj x'_j modulo 2^32 over offset-binary operands (W' = W + 2^(bits-1), x' = x + 2^15:
 * all products unsigned, so no sign extension; the offsets' terms are constants of the row, in its
 * bias b', or of the input, corr = -2^(bits-1) sum_j x'_j, the same for every row). In flash each
 * group of four rows is its four biases (32 bits, little-endian) then its weights column by column
 * (w0[j], w1[j], w2[j], w3[j]; int16 low byte first), so each activation is loaded once for four
 * rows. On the AVR (cycles, measured in simavr): per row and column 14 with int8 weights (LPM, two
 * MULs, seven adds), 26 with int16 (two LPMs, four MULs), 20 with int16 without the low x low byte
 * products (DNN_W16_HI: their mean is in the bias, quantize.kernel_tables); per column 8 (two
 * loads, the offset, the loop); per group of four rows about 130 (biases, corr, stores). */
/* the kernels' other inputs, in RAM (registers are short), read there by name in the assembly */
static volatile uint32_t layer_corr __attribute__((used));
static volatile uint8_t layer_cols __attribute__((used)), layer_groups __attribute__((used));
static uint32_t *volatile layer_out __attribute__((used)); /* where the next group's sums go */
uint32_t dnn_cpg_layer_acc[DNN_CPG_MAX_ROWS4]; /* the kernels' output (not static: written in assembly) */

#define DNN_ROW8(a)              \
    "lpm %[w], Z+\n\t"           \
    "mul %[w], %[xl]\n\t"        \
    "add %A[" a "], r0\n\t"      \
    "adc %B[" a "], r1\n\t"      \
    "adc %C[" a "], %[zero]\n\t" \
    "adc %D[" a "], %[zero]\n\t" \
    "mul %[w], %[xh]\n\t"        \
    "add %B[" a "], r0\n\t"      \
    "adc %C[" a "], r1\n\t"      \
    "adc %D[" a "], %[zero]\n\t"
#define DNN_ROW16(a)             \
    "lpm %[w], Z+\n\t"           \
    "lpm %[wh], Z+\n\t"          \
    "mul %[w], %[xl]\n\t"        \
    "add %A[" a "], r0\n\t"      \
    "adc %B[" a "], r1\n\t"      \
    "adc %C[" a "], %[zero]\n\t" \
    "adc %D[" a "], %[zero]\n\t" \
    "mul %[wh], %[xh]\n\t"       \
    "add %C[" a "], r0\n\t"      \
    "adc %D[" a "], r1\n\t"      \
    "mul %[wh], %[xl]\n\t"       \
    "add %B[" a "], r0\n\t"      \
    "adc %C[" a "], r1\n\t"      \
    "adc %D[" a "], %[zero]\n\t" \
    "mul %[w], %[xh]\n\t"        \
    "add %B[" a "], r0\n\t"      \
    "adc %C[" a "], r1\n\t"      \
    "adc %D[" a "], %[zero]\n\t"
#define DNN_ROW16_HI(a)          \
    "lpm %[w], Z+\n\t"           \
    "lpm %[wh], Z+\n\t"          \
    "mul %[wh], %[xh]\n\t"       \
    "add %C[" a "], r0\n\t"      \
    "adc %D[" a "], r1\n\t"      \
    "mul %[wh], %[xl]\n\t"       \
    "add %B[" a "], r0\n\t"      \
    "adc %C[" a "], r1\n\t"      \
    "adc %D[" a "], %[zero]\n\t" \
    "mul %[w], %[xh]\n\t"        \
    "add %B[" a "], r0\n\t"      \
    "adc %C[" a "], r1\n\t"      \
    "adc %D[" a "], %[zero]\n\t"
/* a group's start: its four biases from flash, plus corr */
#define DNN_BIAS(a)                         \
    "lpm %A[" a "], Z+\n\t"                 \
    "lpm %B[" a "], Z+\n\t"                 \
    "lpm %C[" a "], Z+\n\t"                 \
    "lpm %D[" a "], Z+\n\t"                 \
    "lds %[w], layer_corr\n\t"              \
    "add %A[" a "], %[w]\n\t"               \
    "lds %[w], layer_corr+1\n\t"            \
    "adc %B[" a "], %[w]\n\t"               \
    "lds %[w], layer_corr+2\n\t"            \
    "adc %C[" a "], %[w]\n\t"               \
    "lds %[w], layer_corr+3\n\t"            \
    "adc %D[" a "], %[w]\n\t"
#define DNN_STORE(a)          \
    "st X+, %A[" a "]\n\t"    \
    "st X+, %B[" a "]\n\t"    \
    "st X+, %C[" a "]\n\t"    \
    "st X+, %D[" a "]\n\t"
/* a group's end: back to x[0] (X), the four sums stored through X at layer_out, which moves on */
#define DNN_GROUP_END                                                   \
    "lds %[w], layer_cols\n\t"                                          \
    "sub r26, %[w]\n\t"                                                 \
    "sbc r27, %[zero]\n\t"                                              \
    "sub r26, %[w]\n\t"                                                 \
    "sbc r27, %[zero]\n\t"                                              \
    "mov %[xl], r26\n\t"                                                \
    "mov %[xh], r27\n\t"                                                \
    "lds r26, layer_out\n\t"                                            \
    "lds r27, layer_out+1\n\t"                                          \
    DNN_STORE("a0") DNN_STORE("a1") DNN_STORE("a2") DNN_STORE("a3")       \
    "sts layer_out, r26\n\t"                                            \
    "sts layer_out+1, r27\n\t"                                          \
    "mov r26, %[xl]\n\t"                                                \
    "mov r27, %[xh]\n\t"

__attribute__((noinline)) static void layer_u8(const uint8_t *w, const int16_t *x) {
#ifdef __AVR__
    uint32_t a0, a1, a2, a3;
    uint8_t zero = 0, wv, xl, xh, n;
    __asm__ volatile(
        "10:\n\t"
        DNN_BIAS("a0") DNN_BIAS("a1") DNN_BIAS("a2") DNN_BIAS("a3")
        "lds %[n], layer_cols\n\t"
        "1:\n\t"
        "ld %[xl], X+\n\t"
        "ld %[xh], X+\n\t"
        "subi %[xh], 0x80\n\t" /* x' = x + 2^15 */
        DNN_ROW8("a0") DNN_ROW8("a1") DNN_ROW8("a2") DNN_ROW8("a3")
        "dec %[n]\n\t"
        "brne 1b\n\t"
        DNN_GROUP_END
        "lds %[w], layer_groups\n\t"
        "dec %[w]\n\t"
        "sts layer_groups, %[w]\n\t"
        "breq 11f\n\t"
        "rjmp 10b\n\t"
        "11:\n\t"
        "clr __zero_reg__\n\t"
        : [a0] "=&r"(a0), [a1] "=&r"(a1), [a2] "=&r"(a2), [a3] "=&r"(a3), [n] "=&r"(n), [w] "=&r"(wv),
          [xl] "=&r"(xl), [xh] "=&d"(xh), "+z"(w), "+x"(x)
        : [zero] "r"(zero)
        : "r0", "memory");
#else
    uint32_t *out = dnn_cpg_layer_acc;
    for (uint8_t g = 0; g < layer_groups; ++g, out += 4) {
        for (uint8_t r = 0; r < 4; ++r, w += 4) {
            out[r] = layer_corr + ((uint32_t)w[0] | ((uint32_t)w[1] << 8) | ((uint32_t)w[2] << 16) | ((uint32_t)w[3] << 24));
        }
        for (uint8_t j = 0; j < layer_cols; ++j, w += 4) {
            uint32_t xo = (uint16_t)((uint16_t)x[j] ^ 0x8000u);
            for (uint8_t r = 0; r < 4; ++r) {
                out[r] += (uint32_t)w[r] * xo;
            }
        }
    }
#endif
}

/* int16 weights; low: with the low x low byte products (DNN_W16), else without (DNN_W16_HI) */
#define DNN_U16_ASM(ROW)                                            \
    "10:\n\t"                                                       \
    DNN_BIAS("a0") DNN_BIAS("a1") DNN_BIAS("a2") DNN_BIAS("a3")     \
    "lds %[n], layer_cols\n\t"                                      \
    "1:\n\t"                                                        \
    "ld %[xl], X+\n\t"                                              \
    "ld %[xh], X+\n\t"                                              \
    "subi %[xh], 0x80\n\t"                                          \
    ROW("a0") ROW("a1") ROW("a2") ROW("a3")                         \
    "dec %[n]\n\t"                                                  \
    "breq 2f\n\t" /* the loop is beyond brne's reach */             \
    "rjmp 1b\n\t"                                                   \
    "2:\n\t"                                                        \
    DNN_GROUP_END                                                   \
    "lds %[w], layer_groups\n\t"                                    \
    "dec %[w]\n\t"                                                  \
    "sts layer_groups, %[w]\n\t"                                    \
    "breq 11f\n\t"                                                  \
    "rjmp 10b\n\t"                                                  \
    "11:\n\t"                                                       \
    "clr __zero_reg__\n\t"
#define DNN_U16_OPERANDS                                                                              \
    : [a0] "=&r"(a0), [a1] "=&r"(a1), [a2] "=&r"(a2), [a3] "=&r"(a3), [n] "=&r"(n), [w] "=&r"(wv),  \
      [wh] "=&r"(wh), [xl] "=&r"(xl), [xh] "=&d"(xh), "+z"(w), "+x"(x)                               \
    : [zero] "r"(zero)                                                                                \
    : "r0", "memory"

__attribute__((noinline)) static void layer_u16(const uint8_t *w, const int16_t *x, uint8_t low) {
#ifdef __AVR__
    uint32_t a0, a1, a2, a3;
    uint8_t zero = 0, wv, wh, xl, xh, n;
    if (low) {
        __asm__ volatile(DNN_U16_ASM(DNN_ROW16) DNN_U16_OPERANDS);
    } else {
        __asm__ volatile(DNN_U16_ASM(DNN_ROW16_HI) DNN_U16_OPERANDS);
    }
#else
    uint32_t *out = dnn_cpg_layer_acc;
    for (uint8_t g = 0; g < layer_groups; ++g, out += 4) {
        for (uint8_t r = 0; r < 4; ++r, w += 4) {
            out[r] = layer_corr + ((uint32_t)w[0] | ((uint32_t)w[1] << 8) | ((uint32_t)w[2] << 16) | ((uint32_t)w[3] << 24));
        }
        for (uint8_t j = 0; j < layer_cols; ++j, w += 8) {
            uint16_t xo = (uint16_t)((uint16_t)x[j] ^ 0x8000u);
            uint32_t xl = xo & 0xFF, xh = xo >> 8;
            for (uint8_t r = 0; r < 4; ++r) {
                uint32_t wl = w[2 * r], wh = w[2 * r + 1];
                out[r] += ((wh * xh) << 16) + ((wh * xl + wl * xh) << 8) + (low ? wl * xl : 0u);
            }
        }
    }
#endif
}

static inline int16_t sat16(int32_t v) {
    return v > 32767 ? 32767 : (v < -32768 ? -32768 : (int16_t)v);
}

/* v >> s (arithmetic) for 0 <= s < 32, by whole bytes first: avr-gcc shifts by a variable count
 * one bit per loop turn, 4-6 cycles per bit on 32 bits. */
static inline int32_t sar32(int32_t v, uint8_t s) {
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

/* 2^(s - 1), s = 1..24: the rounding term of shift_round (avr-gcc shifts 1 by a variable count bit by bit) */
static const uint32_t HALF_ULP[25] PROGMEM = {
    0, 1UL << 0, 1UL << 1, 1UL << 2, 1UL << 3, 1UL << 4, 1UL << 5, 1UL << 6, 1UL << 7, 1UL << 8, 1UL << 9,
    1UL << 10, 1UL << 11, 1UL << 12, 1UL << 13, 1UL << 14, 1UL << 15, 1UL << 16, 1UL << 17, 1UL << 18,
    1UL << 19, 1UL << 20, 1UL << 21, 1UL << 22, 1UL << 23};

/* v / 2^s rounded half up (s > 0), v * 2^-s saturated (s < 0). For 0 < s <= 24, (v + 2^(s-1)) >> s:
 * the accumulators stay below 0.9 2^31 (quantize.py), so adding 2^23 cannot overflow. */
static inline int32_t shift_round(int32_t v, int8_t s) {
    if (s > 0) {
        if (s <= 24) {
            return sar32(v + (int32_t)DNN_PGM_U32(HALF_ULP + s), (uint8_t)s);
        }
        return (sar32(v, (uint8_t)(s - 1)) + 1) >> 1;
    }
    if (s < 0) {
        int32_t lim = INT32_MAX >> -s;
        return v > lim ? INT32_MAX : (v < -lim ? -INT32_MAX : v * ((int32_t)1 << -s));
    }
    return v;
}

/* round(v * mult) half away from zero, saturated to int16, from the bits of the float product
 * (avr-libc's float compare and conversion routines cost several hundred cycles). */
static int16_t float_to_q(float v, float mult) {
    union {
        float f;
        uint32_t u;
    } b;
    b.f = v * mult;
    uint8_t hi = (uint8_t)(b.u >> 24);
    uint8_t e = (uint8_t)((uint8_t)(hi << 1) | (uint8_t)((uint8_t)(b.u >> 16) >> 7));
    if (e < 126) { /* |q| < 0.5 (and zero, subnormals) */
        return 0;
    }
    if (e >= 142) { /* |q| >= 2^15 (and inf, nan) */
        return (hi & 0x80) ? -32768 : 32767;
    }
    /* |q| = m 2^(e - 150), m = 1.mantissa in 24 bits; 2|q| = m >> (149 - e), 8 <= 149 - e <= 23 */
    uint8_t sh = (uint8_t)(149 - e);
    uint16_t m2;
    if (sh >= 16) {
        m2 = (uint8_t)((uint8_t)(b.u >> 16) | 0x80);
        sh = (uint8_t)(sh - 16);
    } else {
        m2 = (uint16_t)((uint16_t)(b.u >> 8) | 0x8000u);
        sh = (uint8_t)(sh - 8);
    }
    while (sh--) {
        m2 >>= 1;
    }
    uint16_t mag = (uint16_t)((m2 + 1u) >> 1);
    if (hi & 0x80) {
        return (int16_t)-(int32_t)mag;
    }
    return mag > 32767 ? 32767 : (int16_t)mag;
}

/* f(|x|) in Q14 from a 257-entry table of f on [0, 8] (step 1/32), x = acc / 2^facc, linear
 * interpolation on 8 fraction bits (|x| truncated to 1/8192 first); |x| >= 8 gives the last entry.
 * On the AVR in assembly (about 60 cycles; avr-gcc's code took 150): |acc| >> (facc - 13) by whole
 * bytes, then bits; the interpolation d f / 256 as dh f + (dl f + 128) / 256 (d = 256 dh + dl). */
static inline __attribute__((always_inline)) int16_t lut_q14(const int16_t *table, int32_t acc, int8_t facc) {
    uint32_t a = acc < 0 ? (uint32_t)0 - (uint32_t)acc : (uint32_t)acc;
    if (facc < 13) {
        uint8_t s = (uint8_t)(13 - facc);
        if (a >= (0x10000UL >> s)) {
            return DNN_PGM_I16(table + 256);
        }
        acc = (int32_t)(a << s);
        facc = 13;
    }
#ifdef __AVR__
    uint8_t s = (uint8_t)(facc - 13), zero, t1l, t1h;
    uint16_t t0;
    __asm__(
        "sbrs %D[a], 7\n\t"
        "rjmp 1f\n\t"
        "com %D[a]\n\t"
        "com %C[a]\n\t"
        "com %B[a]\n\t"
        "neg %A[a]\n\t"
        "sbci %B[a], 0xFF\n\t"
        "sbci %C[a], 0xFF\n\t"
        "sbci %D[a], 0xFF\n\t"
        "1:\n\t"
        "cpi %[s], 16\n\t"
        "brlo 2f\n\t"
        "movw %A[a], %C[a]\n\t"
        "clr %C[a]\n\t"
        "clr %D[a]\n\t"
        "subi %[s], 16\n\t"
        "2:\n\t"
        "cpi %[s], 8\n\t"
        "brlo 3f\n\t"
        "mov %A[a], %B[a]\n\t"
        "mov %B[a], %C[a]\n\t"
        "mov %C[a], %D[a]\n\t"
        "clr %D[a]\n\t"
        "subi %[s], 8\n\t"
        "3:\n\t"
        "tst %[s]\n\t"
        "breq 5f\n\t"
        "4:\n\t"
        "lsr %D[a]\n\t"
        "ror %C[a]\n\t"
        "ror %B[a]\n\t"
        "ror %A[a]\n\t"
        "dec %[s]\n\t"
        "brne 4b\n\t"
        "5:\n\t"
        "clr %[zero]\n\t"
        "or %D[a], %C[a]\n\t"
        "brne 6f\n\t" /* |x| >= 8 */
        "add r30, %B[a]\n\t"
        "adc r31, %[zero]\n\t"
        "add r30, %B[a]\n\t"
        "adc r31, %[zero]\n\t"
        "lpm %A[t0], Z+\n\t"
        "lpm %B[t0], Z+\n\t"
        "lpm %[t1l], Z+\n\t"
        "lpm %[t1h], Z\n\t"
        "sub %[t1l], %A[t0]\n\t"
        "sbc %[t1h], %B[t0]\n\t"
        "mul %[t1l], %A[a]\n\t"
        "sbrc r0, 7\n\t"
        "inc r1\n\t"
        "add %A[t0], r1\n\t"
        "adc %B[t0], %[zero]\n\t"
        "mulsu %[t1h], %A[a]\n\t"
        "add %A[t0], r0\n\t"
        "adc %B[t0], r1\n\t"
        "clr __zero_reg__\n\t"
        "rjmp 7f\n\t"
        "6:\n\t"
        "subi r30, 0x00\n\t" /* table + 256 entries */
        "sbci r31, 0xFE\n\t"
        "lpm %A[t0], Z+\n\t"
        "lpm %B[t0], Z\n\t"
        "7:\n\t"
        : [a] "+a"(acc), [s] "+d"(s), [t0] "=&r"(t0), [t1l] "=&r"(t1l), [t1h] "=&a"(t1h), [zero] "=&r"(zero),
          "+z"(table)
        :
        : "r0");
    return (int16_t)t0;
#else
    uint8_t s = (uint8_t)(facc - 13);
    a = acc < 0 ? (uint32_t)0 - (uint32_t)acc : (uint32_t)acc;
    a >>= s;
    if (a >= 0x10000UL) {
        return DNN_PGM_I16(table + 256);
    }
    uint16_t q = (uint16_t)a;
    const int16_t *t = table + (q >> 8);
    int16_t t0 = DNN_PGM_I16(t), d = (int16_t)(DNN_PGM_I16(t + 1) - t0);
    return (int16_t)(t0 + (int16_t)(((int32_t)d * (uint8_t)q + 128) >> 8));
#endif
}

/* The activation of one row: acc with facc fractional bits -> int16 (see dnn_qlayer_t). */
static inline __attribute__((always_inline)) int16_t activate(int32_t a, int8_t fa, uint8_t act, uint8_t out_frac) {
    if (act == DNN_ACT_TANH) {
        int16_t t = lut_q14(DNN_CPG_TANH_LUT, a, fa);
        return a < 0 ? (int16_t)-t : t;
    }
    if (act == DNN_ACT_ELU && a < 0) {
        int16_t e = lut_q14(DNN_CPG_EXPM1_LUT, a, fa); /* expm1(-|x|), Q14, to out_frac <= 14 bits */
        uint8_t k = (uint8_t)(14 - out_frac);
        return k ? (int16_t)((int16_t)(e + (int16_t)(1 << (k - 1))) >> k) : e;
    }
    return sat16(shift_round(a, (int8_t)(fa - out_frac)));
}

/* The accumulators of row groups g0 .. g0 + ng - 1 (four rows each) of a layer into dnn_cpg_layer_acc. */
static void layer_groups_acc(const dnn_qlayer_t *L, uint8_t g0, uint8_t ng, const int16_t *x) {
    uint32_t sx = 0;
    for (uint8_t j = 0; j < L->cols; ++j) {
        sx += (uint16_t)((uint16_t)x[j] ^ 0x8000u);
    }
    layer_corr = (uint32_t)0 - (L->bits == DNN_W8 ? sx << 7 : sx << 15);
    layer_cols = L->cols;
    layer_groups = ng;
    layer_out = dnn_cpg_layer_acc;
    const uint8_t *w = L->w + g0 * (uint16_t)(16u + 4u * L->cols * (L->bits == DNN_W8 ? 1u : 2u));
    if (L->bits == DNN_W8) {
        layer_u8(w, x);
    } else {
        layer_u16(w, x, L->bits == DNN_W16);
    }
}

/* One fixed-point layer (descriptor in flash); bias_add (RAM, or NULL) is added to the accumulators. */
static void run_qlayer(const dnn_qlayer_t *desc, const int32_t *bias_add, const int16_t *x, int16_t *y,
                       int32_t *y32) {
    dnn_qlayer_t L;
    DNN_PGM_COPY(&L, desc, sizeof(L));
    layer_groups_acc(&L, 0, (uint8_t)((L.rows + 3u) / 4u), x);
    const int8_t *fp = L.facc;
    if (L.act == DNN_ACT_RAW) {
        for (uint8_t i = 0; i < L.rows; ++i) {
            y32[i] = (int32_t)(dnn_cpg_layer_acc[i] + (bias_add ? (uint32_t)bias_add[i] : 0u));
        }
    } else if (L.act == DNN_ACT_TANH && bias_add) {
        for (uint8_t i = 0; i < L.rows; ++i) {
            y[i] = activate((int32_t)(dnn_cpg_layer_acc[i] + (uint32_t)bias_add[i]), DNN_PGM_I8(fp++), DNN_ACT_TANH, 0);
        }
    } else if (L.act == DNN_ACT_TANH) {
        for (uint8_t i = 0; i < L.rows; ++i) {
            y[i] = activate((int32_t)dnn_cpg_layer_acc[i], DNN_PGM_I8(fp++), DNN_ACT_TANH, 0);
        }
    } else {
        for (uint8_t i = 0; i < L.rows; ++i) {
            y[i] = activate((int32_t)dnn_cpg_layer_acc[i], DNN_PGM_I8(fp++), L.act, L.out_frac);
        }
    }
}

/* Row groups g0 .. g0 + ng - 1 of a RAW layer: y32 indexed by the layer's rows. */
static void run_raw_groups(const dnn_qlayer_t *desc, uint8_t g0, uint8_t ng, const int16_t *x, int32_t *y32) {
    dnn_qlayer_t L;
    DNN_PGM_COPY(&L, desc, sizeof(L));
    layer_groups_acc(&L, g0, ng, x);
    uint8_t i0 = (uint8_t)(4u * g0), i1 = (uint8_t)(4u * (g0 + ng)) < L.rows ? (uint8_t)(4u * (g0 + ng)) : L.rows;
    for (uint8_t i = i0; i < i1; ++i) {
        y32[i] = (int32_t)dnn_cpg_layer_acc[i - i0];
    }
}

/* sin(2 pi p / 2^32) in Q15 from a 1025-entry table over one turn, linear interpolation on 8 bits. */
static int16_t sin_q15(uint32_t p) {
    uint16_t top = (uint16_t)(p >> 16);
    const int16_t *t = DNN_CPG_SIN_LUT + (top >> 6);
    int16_t t0 = DNN_PGM_I16(t), d = (int16_t)(DNN_PGM_I16(t + 1) - t0);
    uint8_t f = (uint8_t)(top << 2) | (uint8_t)((uint8_t)(p >> 8) >> 6);
    return (int16_t)(t0 + (int16_t)(((int32_t)d * f + 128) >> 8));
}

/* r sin in Q13: r unsigned Q14 (the radius), sin Q15, the product's high half rounded. */
static int16_t radius_times(uint16_t r, int16_t sn) {
    return (int16_t)(((int32_t)sn * r + 0x8000L) >> 16);
}

static int16_t buf_a[DNN_CPG_MAX_WIDTH], buf_b[DNN_CPG_MAX_WIDTH];
static int16_t harmonics[3 * DNN_CPG_N_OSC]; /* [x_k + y_k, y_k, x_k], k = 1..n */

void dnn_cpg_reset(dnn_cpg_t *s) {
    s->started = 0;
    s->prepared = 0;
}

uint16_t dnn_cpg_sizeof(void) { return (uint16_t)sizeof(dnn_cpg_t); }

void dnn_cpg_command_in_effect(const dnn_cpg_t *s, float *cmd) { memcpy(cmd, s->cmd, sizeof(s->cmd)); }

static void encoder_start(dnn_cpg_t *s, const float *cmd) {
    memcpy(s->enc_cmd, cmd, sizeof(s->enc_cmd));
    for (uint8_t j = 0; j < DNN_CPG_MOTION_DIM; ++j) {
        s->enc_a[j] = cmd[j] / DNN_PGM_FLOAT(DNN_CPG_MOTION_SCALE + j);
    }
    s->enc_layer = 0;
    s->enc_row = 0;
    s->encoding = 1;
}

void dnn_cpg_set_command(dnn_cpg_t *s, const float *cmd) {
    memcpy(s->latest, cmd, sizeof(s->latest));
    s->have_latest = 1;
    if (!s->encoding && s->have_cmd && memcmp(s->cmd, cmd, sizeof(s->cmd)) != 0) {
        encoder_start(s, cmd);
    }
}

/* The head's output (omega0 logit, mu logit, motion embedding) -> the step's coefficients. */
static void encoder_coefficients(dnn_cpg_t *s, const float *x) {
    float omega0 = DNN_CPG_OMEGA_LOW + DNN_CPG_OMEGA_SPAN / (1.0f + expf(-x[0]));
    float mu = DNN_CPG_MU_LOW + DNN_CPG_MU_SPAN / (1.0f + expf(-x[1]));
    s->enc_mu = mu;
    s->enc_decay = expf(-2.0f * mu * DNN_CPG_DT);
    s->enc_growth = (1.0f - s->enc_decay) / mu;
    s->enc_dphase = (uint32_t)(omega0 * DNN_CPG_DT * DNN_CPG_TURN_COUNTS + 0.5f);
    for (uint8_t j = 0; j < DNN_CPG_MOTION_EMB; ++j) {
        s->enc_memb[j] = float_to_q(x[2 + j], DNN_CPG_MEMB_MULT);
    }
}

/* The motion embedding's term of the first complex layer, in its robot-embedding part's formats:
 * half of its row groups (half = 0, 1: two slices). */
static void encoder_c1_term(dnn_cpg_t *s, uint8_t half) {
    uint8_t groups = (uint8_t)((DNN_CPG_C1_ROWS + 3u) / 4u), first = (uint8_t)(groups / 2u);
    uint8_t g0 = half ? first : 0, ng = half ? (uint8_t)(groups - first) : first;
    run_raw_groups(&DNN_CPG_C1M, g0, ng, s->enc_memb, s->enc_c1_bias);
    uint8_t i1 = (uint8_t)(4u * (g0 + ng)) < DNN_CPG_C1_ROWS ? (uint8_t)(4u * (g0 + ng)) : DNN_CPG_C1_ROWS;
    for (uint8_t i = (uint8_t)(4u * g0); i < i1; ++i) {
        int8_t shift = (int8_t)(DNN_PGM_I8(DNN_CPG_C1M_FACC + i) - DNN_PGM_I8(DNN_CPG_C1R_FACC + i));
        s->enc_c1_bias[i] = shift_round(s->enc_c1_bias[i], shift);
    }
}

/* One slice of the motion encoder; 1 when its command took effect. */
static uint8_t encoder_slice(dnn_cpg_t *s) {
    if (!s->encoding) {
        return 0;
    }
    if (s->enc_layer == DNN_CPG_N_MOTION_LAYERS) { /* a slice: the coefficients */
        encoder_coefficients(s, (DNN_CPG_N_MOTION_LAYERS & 1) ? s->enc_b : s->enc_a);
        s->enc_layer++;
        return 0;
    }
    if (s->enc_layer == DNN_CPG_N_MOTION_LAYERS + 1) { /* a slice: half the per-command term */
        encoder_c1_term(s, 0);
        s->enc_layer++;
        return 0;
    }
    if (s->enc_layer > DNN_CPG_N_MOTION_LAYERS) { /* the last slice: the other half, then all take effect */
        encoder_c1_term(s, 1);
        memcpy(s->cmd, s->enc_cmd, sizeof(s->cmd));
        s->mu = s->enc_mu;
        s->decay = s->enc_decay;
        s->growth = s->enc_growth;
        s->dphase = s->enc_dphase;
        memcpy(s->c1_bias, s->enc_c1_bias, sizeof(s->c1_bias));
        s->have_cmd = 1;
        s->encoding = 0;
        s->prepared = 0;
        if (s->have_latest && memcmp(s->latest, s->cmd, sizeof(s->cmd)) != 0) {
            encoder_start(s, s->latest);
        }
        return 1;
    }
    /* float rows, whole, up to DNN_CPG_ENCODE_MACS multiply-adds a slice (at least one row), an ELU
     * row counting DNN_CPG_ENCODE_ELU_MACS more (its expf costs about as many) */
    uint16_t used = 0;
    while (s->enc_layer < DNN_CPG_N_MOTION_LAYERS) {
        dnn_flayer_t L;
        DNN_PGM_COPY(&L, DNN_CPG_MOTION + s->enc_layer, sizeof(L));
        uint16_t cost = (uint16_t)(L.cols + (L.elu ? DNN_CPG_ENCODE_ELU_MACS : 0));
        if (used > 0 && used + cost > DNN_CPG_ENCODE_MACS) {
            break;
        }
        const float *x = (s->enc_layer & 1) ? s->enc_b : s->enc_a;
        float *y = (s->enc_layer & 1) ? s->enc_a : s->enc_b;
        uint8_t i = s->enc_row;
        const float *w = L.w + (uint16_t)i * L.cols;
        float acc = 0.0f;
        for (uint8_t j = 0; j < L.cols; ++j) {
            acc += DNN_PGM_FLOAT(w + j) * x[j];
        }
        acc += DNN_PGM_FLOAT(L.b + i);
        y[i] = (L.elu && acc < 0.0f) ? expf(acc) - 1.0f : acc;
        used = (uint16_t)(used + cost);
        if (++s->enc_row == L.rows) {
            s->enc_row = 0;
            s->enc_layer++;
        }
    }
    return 0;
}

/* The next step's observation-independent part: the exact Hopf step (meped_rl.modules.hopf.
 * hopf_exact_step) and the harmonics' term of the first complex layer (with its bias and the
 * command's term). Every harmonic obeys the same radial equation u' = 2u(mu - u) from the same
 * on-cycle start, so they share one radius; the k-th turns k times as fast: phase k phi, with phi
 * a 32-bit fraction of a turn advanced by omega0 dt each step (it wraps exactly). */
static void prepare(dnn_cpg_t *s) {
    MARK(0);
    float r = s->radius;
    r = r / sqrtf(s->decay + (r * r) * s->growth);
    s->radius = r;
    s->phase += s->dphase;
    uint16_t rq = (uint16_t)(r * (2.0f * DNN_CPG_Z_MULT) + 0.5f); /* r 2^(z_frac + 1) < 2^16 */
    uint32_t p = 0;
    for (uint8_t k = 0; k < DNN_CPG_N_OSC; ++k) {
        p += s->phase;
        int16_t x = radius_times(rq, sin_q15(p + 0x40000000UL)), y = radius_times(rq, sin_q15(p));
        harmonics[k] = sat16((int32_t)x + y);
        harmonics[DNN_CPG_N_OSC + k] = y;
        harmonics[2 * DNN_CPG_N_OSC + k] = x;
    }
    MARK(1);
    /* The complex product in three multiplies: A over x + y, B over y, C over x (with the biases);
     * real rows A + B, imaginary rows A + C, in A's row formats. */
    const uint8_t h = DNN_CPG_C1_ROWS / 2;
    run_qlayer(&DNN_CPG_C1A, NULL, harmonics, NULL, s->c1_pre);
    memcpy(s->c1_pre + h, s->c1_pre, h * sizeof(int32_t));
    run_qlayer(&DNN_CPG_C1B, s->c1_pre, harmonics + DNN_CPG_N_OSC, NULL, s->c1_pre);
    run_qlayer(&DNN_CPG_C1C, s->c1_pre + h, harmonics + 2 * DNN_CPG_N_OSC, NULL, s->c1_pre + h);
    for (uint8_t i = 0; i < DNN_CPG_C1_ROWS; ++i) { /* to the robot-embedding part's formats, with the command's term */
        uint8_t k = i < h ? i : (uint8_t)(i - h);
        int8_t shift = (int8_t)(DNN_PGM_I8(DNN_CPG_C1A_FACC + k) - DNN_PGM_I8(DNN_CPG_C1R_FACC + i));
        s->c1_pre[i] = shift_round(s->c1_pre[i], shift) + s->c1_bias[i];
    }
    MARK(2);
    s->prepared = 1;
}

uint8_t dnn_cpg_background(dnn_cpg_t *s) {
    uint8_t took_effect = encoder_slice(s);
    if (s->started && !s->prepared) {
        prepare(s);
    }
    return took_effect;
}

void dnn_cpg_step(dnn_cpg_t *s, const float *obs, int16_t *target_q) {
    /* A (re)start runs on the latest command: encode it now unless it is the one in effect. */
    if (!s->have_cmd || (!s->started && (s->encoding || memcmp(s->latest, s->cmd, sizeof(s->cmd)) != 0))) {
        if (!s->encoding || memcmp(s->enc_cmd, s->latest, sizeof(s->enc_cmd)) != 0) {
            encoder_start(s, s->latest);
        }
        while (!encoder_slice(s)) {
        }
    }
    if (!s->started) { /* on the cycle at phase 0 */
        s->radius = sqrtf(s->mu);
        s->phase = 0;
        s->started = 1;
        s->prepared = 0;
    }
    if (!s->prepared) { /* no dnn_cpg_background since the last step (or a (re)start) */
        prepare(s);
    }
    MARK(3);
    /* Robot-state encoder; its last layer gives the robot embedding. */
    for (uint8_t j = 0; j < DNN_CPG_OBS_DIM; ++j) {
        buf_a[j] = float_to_q(obs[j], DNN_PGM_FLOAT(DNN_CPG_ROBOT_IN_MULT + j));
    }
    MARK(4);
    int16_t *x = buf_a, *y = buf_b;
    for (uint8_t l = 0; l < DNN_CPG_N_ROBOT_LAYERS; ++l) {
        run_qlayer(DNN_CPG_ROBOT + l, NULL, x, y, NULL);
        int16_t *t = x;
        x = y;
        y = t;
    }
    MARK(5);
    /* Complex MLP: the first layer's robot-embedding part on top of the prepared term, then the rest;
     * the last gives the targets. */
    run_qlayer(&DNN_CPG_C1R, s->c1_pre, x, y, NULL);
    MARK(6);
    x = y;
    y = (x == buf_a) ? buf_b : buf_a;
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
    s->prepared = 0;
    MARK(7);
}
