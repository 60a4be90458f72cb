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
    uint32_t *out = layer_out;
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
    uint32_t *out = layer_out;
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

/* The accumulators of row groups g0 .. g0 + ng - 1 (four rows each) of a layer into out (4 ng values). */
static void layer_groups_acc(const dnn_qlayer_t *L, uint8_t g0, uint8_t ng, const int16_t *x, uint32_t *out) {
    uint32_t sx = 0;
    for (uint8_t j = 0; j < L->cols; ++j) {
        sx += (uint16_t)((uint16_t)x[j] ^ 0x8000u);
    }
    layer_corr = (uint32_t)0 - (L->bits == DNN_W8 ? sx << 7 : sx << 15);
    layer_cols = L->cols;
    layer_groups = ng;
    layer_out = out;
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
    layer_groups_acc(&L, 0, (uint8_t)((L.rows + 3u) / 4u), x, dnn_cpg_layer_acc);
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
    } else if (bias_add) {
        for (uint8_t i = 0; i < L.rows; ++i) {
            y[i] = activate((int32_t)(dnn_cpg_layer_acc[i] + (uint32_t)bias_add[i]), DNN_PGM_I8(fp++), L.act,
                            L.out_frac);
        }
    } else {
        for (uint8_t i = 0; i < L.rows; ++i) {
            y[i] = activate((int32_t)dnn_cpg_layer_acc[i], DNN_PGM_I8(fp++), L.act, L.out_frac);
        }
    }
}

/* A RAW layer's accumulators (descriptor in flash) into out (its rows padded to four). */
static void raw_acc(const dnn_qlayer_t *desc, const int16_t *x, uint32_t *out) {
    dnn_qlayer_t L;
    DNN_PGM_COPY(&L, desc, sizeof(L));
    layer_groups_acc(&L, 0, (uint8_t)((L.rows + 3u) / 4u), x, out);
}

static int16_t buf_a[DNN_CPG_MAX_WIDTH], buf_b[DNN_CPG_MAX_WIDTH];
static int32_t c1_pre[DNN_CPG_C1_ROWS]; /* the first complex layer's harmonics term, bias and command term */

#if (DNN_CPG_PHASE_N & (DNN_CPG_PHASE_N - 1)) != 0 || DNN_CPG_PHASE_N > 256
#error "the harmonics' phase table needs a power of two of at most 256 phases"
#endif

static const uint8_t GRID_N[DNN_CPG_MOTION_DIM] = DNN_CPG_GRID_N_INIT;
static const uint16_t GRID_STRIDE[DNN_CPG_MOTION_DIM] = DNN_CPG_GRID_STRIDE_INIT;
static const uint16_t GRID_AT[DNN_CPG_MOTION_DIM] = DNN_CPG_GRID_AT_INIT;

void dnn_cpg_reset(dnn_cpg_t *s) { s->started = 0; }

uint16_t dnn_cpg_sizeof(void) { return (uint16_t)sizeof(dnn_cpg_t); }

void dnn_cpg_command_in_effect(const dnn_cpg_t *s, float *cmd) { memcpy(cmd, s->cmd, sizeof(s->cmd)); }

void dnn_cpg_motion(const dnn_cpg_t *s, float *out) {
    out[0] = s->omega0;
    out[1] = s->mu;
    for (uint8_t j = 0; j < DNN_CPG_MOTION_EMB; ++j) {
        out[2 + j] = (float)s->memb[j];
    }
}

/* omega0, mu and the motion embedding of cmd from the table, multilinear between the nodes (the
 * specification: meped_rl/export/c/table.py, MotionTable.encode, in the same arithmetic). */
static void table_encode(dnn_cpg_t *s, const float *cmd) {
    float f[DNN_CPG_MOTION_DIM];
    uint16_t base = 0;
    for (uint8_t d = 0; d < DNN_CPG_MOTION_DIM; ++d) {
        uint8_t n = GRID_N[d], i = 0;
        f[d] = 0.0f;
        if (n < 2) {
            continue;
        }
        const float *nodes = DNN_CPG_GRID_NODES + GRID_AT[d];
        float x = cmd[d], lo = DNN_PGM_FLOAT(nodes), hi = DNN_PGM_FLOAT(nodes + n - 1);
        x = x < lo ? lo : (x > hi ? hi : x); /* NaN stays NaN: refused before (motion_core.c, host.py) */
        uint8_t top = (uint8_t)(n - 2); /* the cell: the last i <= n - 2 with nodes[i] <= x, by bisection */
        while (i < top) {
            uint8_t mid = (uint8_t)((i + top + 1) >> 1);
            if (x >= DNN_PGM_FLOAT(nodes + mid)) {
                i = mid;
            } else {
                top = (uint8_t)(mid - 1);
            }
        }
        float a = DNN_PGM_FLOAT(nodes + i);
        f[d] = (x - a) / (DNN_PGM_FLOAT(nodes + i + 1) - a);
        base = (uint16_t)(base + i * GRID_STRIDE[d]);
    }
    float omega = 0.0f, mu = 0.0f;
    int32_t acc[DNN_CPG_MOTION_EMB];
    memset(acc, 0, sizeof(acc));
    for (uint8_t corner = 0; corner < (1u << DNN_CPG_MOTION_DIM); ++corner) {
        float w = 1.0f;
        uint16_t idx = base;
        uint8_t skip = 0;
        for (uint8_t d = 0; d < DNN_CPG_MOTION_DIM; ++d) {
            if (GRID_N[d] < 2) {
                skip |= (uint8_t)((corner >> d) & 1u);
            } else if ((corner >> d) & 1u) {
                w = w * f[d];
                idx = (uint16_t)(idx + GRID_STRIDE[d]);
            } else {
                w = w * (1.0f - f[d]);
            }
        }
        if (skip) {
            continue;
        }
        dnn_far_t om = dnn_cpg_omega_mu_at(idx), m = dnn_cpg_memb_at(idx);
        omega = omega + w * DNN_FAR_FLOAT(om);
        mu = mu + w * DNN_FAR_FLOAT(om + 4u);
        uint16_t wq = (uint16_t)(w * 32768.0f + 0.5f);
        for (uint8_t j = 0; j < DNN_CPG_MOTION_EMB; ++j, m += 2u) {
            acc[j] += (int32_t)DNN_FAR_I16(m) * (int32_t)wq;
        }
    }
    for (uint8_t j = 0; j < DNN_CPG_MOTION_EMB; ++j) {
        s->memb[j] = sat16((acc[j] + 16384) >> 15);
    }
    s->omega0 = omega;
    s->mu = mu;
}

/* The coefficients of the exact Hopf step and the motion embedding's term of the first complex layer, in its
 * robot-embedding part's formats. */
static void encode(dnn_cpg_t *s, const float *cmd) {
    MARK(8);
    table_encode(s, cmd);
    MARK(9);
    s->decay = expf(-2.0f * s->mu * DNN_CPG_DT);
    s->growth = (1.0f - s->decay) / s->mu;
    s->dphase = (uint32_t)(s->omega0 * DNN_CPG_DT * DNN_CPG_TURN_COUNTS + 0.5f);
    MARK(10);
    raw_acc(&DNN_CPG_C1M, s->memb, dnn_cpg_layer_acc);
    for (uint8_t i = 0; i < DNN_CPG_C1_ROWS; ++i) {
        s->c1_bias[i] = shift_round((int32_t)dnn_cpg_layer_acc[i], DNN_PGM_I8(DNN_CPG_C1M_SHIFT + i)) +
                        DNN_PGM_I32(DNN_CPG_C1_BIAS + i);
    }
    MARK(11);
    memcpy(s->cmd, cmd, sizeof(s->cmd));
    s->have_cmd = 1;
}

uint8_t dnn_cpg_set_command(dnn_cpg_t *s, const float *cmd) {
    if (s->have_cmd && memcmp(s->cmd, cmd, sizeof(s->cmd)) == 0) {
        return 0;
    }
    encode(s, cmd);
    return 1;
}

/* One row of the harmonics' term: the cubic through the row's four samples t[0..3] (flash), weights w (times the
 * radius), sum_k w[k] t[k] >> DNN_CPG_PHASE_SHIFT rounded. On the AVR in assembly (about 30 cycles a product:
 * a signed 16 x 16 bit product as four MULs, the cross terms sign-extended into the top byte). */
#ifdef __AVR__
#define DNN_MAC16                    \
    "lpm %[tl], Z+\n\t"              \
    "lpm %[th], Z+\n\t"              \
    "ld %[wl], X+\n\t"               \
    "ld %[wh], X+\n\t"               \
    "mul %[tl], %[wl]\n\t"           \
    "add %A[acc], r0\n\t"            \
    "adc %B[acc], r1\n\t"            \
    "adc %C[acc], %[zero]\n\t"       \
    "adc %D[acc], %[zero]\n\t"       \
    "muls %[th], %[wh]\n\t"          \
    "add %C[acc], r0\n\t"            \
    "adc %D[acc], r1\n\t"            \
    "mulsu %[th], %[wl]\n\t"         \
    "sbc %D[acc], %[zero]\n\t"       \
    "add %B[acc], r0\n\t"            \
    "adc %C[acc], r1\n\t"            \
    "adc %D[acc], %[zero]\n\t"       \
    "mulsu %[wh], %[tl]\n\t"         \
    "sbc %D[acc], %[zero]\n\t"       \
    "add %B[acc], r0\n\t"            \
    "adc %C[acc], r1\n\t"            \
    "adc %D[acc], %[zero]\n\t"
#endif
static inline int32_t phase_row(const int16_t *t, const int16_t *w) {
#ifdef __AVR__
    int32_t acc = (int32_t)(DNN_CPG_PHASE_SHIFT > 0 ? (1L << (DNN_CPG_PHASE_SHIFT - 1)) : 0);
    uint8_t tl, th, wl, wh, zero = 0;
    __asm__ volatile(DNN_MAC16 DNN_MAC16 DNN_MAC16 DNN_MAC16 "clr __zero_reg__\n\t"
                     : [acc] "+r"(acc), [tl] "=&a"(tl), [th] "=&a"(th), [wl] "=&a"(wl), [wh] "=&a"(wh), "+z"(t),
                       "+x"(w)
                     : [zero] "r"(zero)
                     : "r0", "memory");
#else
    int32_t acc = (int32_t)w[0] * DNN_PGM_I16(t) + (int32_t)w[1] * DNN_PGM_I16(t + 1) +
                  (int32_t)w[2] * DNN_PGM_I16(t + 2) + (int32_t)w[3] * DNN_PGM_I16(t + 3);
#if DNN_CPG_PHASE_SHIFT > 0
    acc += 1L << (DNN_CPG_PHASE_SHIFT - 1);
#endif
#endif
#if DNN_CPG_PHASE_SHIFT > 0
    return acc >> DNN_CPG_PHASE_SHIFT;
#else
    return acc;
#endif
}

/* The step's observation-independent part: the exact Hopf step (meped_rl.modules.hopf.hopf_exact_step)
 * and the harmonics' term of the first complex layer with its bias and the command's term. Every
 * harmonic obeys the same radial equation u' = 2u(mu - u) from the same on-cycle start, so they share
 * one radius r; the k-th turns k times as fast: phase k phi, with phi a 32-bit fraction of a turn
 * advanced by omega0 dt each step (it wraps exactly). The term is then r G(phi), G read from the
 * phase table (meped_rl/export/c/quantize.py, phase_table) with a Catmull-Rom cubic. */
static void oscillators(dnn_cpg_t *s) {
    MARK(0);
    float r = s->radius;
    r = r / sqrtf(s->decay + (r * r) * s->growth);
    s->radius = r;
    s->phase += s->dphase;
    const uint8_t bits = (uint8_t)(__builtin_ctz(DNN_CPG_PHASE_N));
    uint8_t j = (uint8_t)(s->phase >> (32 - bits));
    float t = (float)(s->phase & (0xFFFFFFFFUL >> bits)) * (1.0f / (float)(1UL << (32 - bits)));
    float t2 = t * t, t3 = t2 * t, rm = r * (0.5f * DNN_CPG_PHASE_WEIGHT_MULT);
    int16_t w[4];
    w[0] = float_to_q(2.0f * t2 - t - t3, rm);
    w[1] = float_to_q(2.0f - 5.0f * t2 + 3.0f * t3, rm);
    w[2] = float_to_q(t + 4.0f * t2 - 3.0f * t3, rm);
    w[3] = float_to_q(t3 - t2, rm);
    MARK(1);
    const uint8_t h = DNN_CPG_C1_ROWS / 2;
    const int16_t *re = DNN_CPG_PHASE_RE + j, *im = DNN_CPG_PHASE_IM + j;
    for (uint8_t i = 0; i < h; ++i, re += DNN_CPG_PHASE_N + 3, im += DNN_CPG_PHASE_N + 3) {
        c1_pre[i] = phase_row(re, w) + s->c1_bias[i];
        c1_pre[h + i] = phase_row(im, w) + s->c1_bias[h + i];
    }
    MARK(2);
}

#if DNN_CPG_OWN_DIM > 0
/* The first robot layer's terms of obs[0 .. DNN_CPG_OWN_DIM - 1] (ROBOT0_OWN, no bias) into s->own_acc; the rest of
 * the layer (DNN_CPG_ROBOT[0]: the other columns, the bias, the activation) adds them as its bias. */
static void own_terms(dnn_cpg_t *s, const float *obs) {
    for (uint8_t j = 0; j < DNN_CPG_OWN_DIM; ++j) {
        buf_a[j] = float_to_q(obs[j], DNN_PGM_FLOAT(DNN_CPG_ROBOT_IN_MULT + j));
    }
    raw_acc(&DNN_CPG_ROBOT0_OWN, buf_a, (uint32_t *)s->own_acc);
    memcpy(s->own_obs, obs, sizeof(s->own_obs));
    s->prepared = 1;
}
#endif

void dnn_cpg_prepare(dnn_cpg_t *s, const float *obs) {
#if DNN_CPG_OWN_DIM > 0
    own_terms(s, obs);
#else
    (void)s;
    (void)obs;
#endif
}

void dnn_cpg_step(dnn_cpg_t *s, const float *obs, int16_t *target_q) {
    if (!s->have_cmd) { /* no command given: none to run on */
        memset(target_q, 0, DNN_CPG_ACTION_DIM * sizeof(int16_t));
        return;
    }
    if (!s->started) { /* on the cycle at phase 0 */
        s->radius = sqrtf(s->mu);
        s->phase = 0;
        s->started = 1;
    }
    oscillators(s);
    MARK(3);
    /* Robot-state encoder; its last layer gives the robot embedding. */
#if DNN_CPG_OWN_DIM > 0
    if (!s->prepared || memcmp(s->own_obs, obs, sizeof(s->own_obs)) != 0) {
        own_terms(s, obs);
    }
    s->prepared = 0;
    for (uint8_t j = DNN_CPG_OWN_DIM; j < DNN_CPG_OBS_DIM; ++j) {
        buf_a[j - DNN_CPG_OWN_DIM] = float_to_q(obs[j], DNN_PGM_FLOAT(DNN_CPG_ROBOT_IN_MULT + j));
    }
    MARK(4);
    run_qlayer(DNN_CPG_ROBOT, s->own_acc, buf_a, buf_b, NULL);
    int16_t *x = buf_b, *y = buf_a;
    for (uint8_t l = 1; l < DNN_CPG_N_ROBOT_LAYERS; ++l) {
#else
    for (uint8_t j = 0; j < DNN_CPG_OBS_DIM; ++j) {
        buf_a[j] = float_to_q(obs[j], DNN_PGM_FLOAT(DNN_CPG_ROBOT_IN_MULT + j));
    }
    MARK(4);
    int16_t *x = buf_a, *y = buf_b;
    for (uint8_t l = 0; l < DNN_CPG_N_ROBOT_LAYERS; ++l) {
#endif
        run_qlayer(DNN_CPG_ROBOT + l, NULL, x, y, NULL);
        int16_t *t = x;
        x = y;
        y = t;
    }
    MARK(5);
    /* Complex MLP: the first layer's robot-embedding part on top of the oscillators' term, then the rest;
     * the last gives the targets. */
    run_qlayer(&DNN_CPG_C1R, c1_pre, x, y, NULL);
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
    MARK(7);
}
