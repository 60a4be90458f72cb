/* Flash access for the model tables: avr-libc's PROGMEM on the AVR, plain memory on the host. */
#ifndef MEPED_DNN_CPG_PGM_H
#define MEPED_DNN_CPG_PGM_H

#include <stdint.h>
#include <string.h>

#ifdef __AVR__
#include <avr/pgmspace.h>
#define DNN_PGM_FLOAT(p) pgm_read_float(p)
#define DNN_PGM_I8(p) ((int8_t)pgm_read_byte(p))
#define DNN_PGM_I16(p) ((int16_t)pgm_read_word(p))
#define DNN_PGM_I32(p) ((int32_t)pgm_read_dword(p))
#define DNN_PGM_U32(p) ((uint32_t)pgm_read_dword(p))
#define DNN_PGM_COPY(dst, src, n) memcpy_P((dst), (src), (n))
/* Tables that may lie beyond the first 64 KiB (the motion table): a section after the code, read with ELPM. */
#define DNN_PGM_FAR __attribute__((section(".text.dnn_cpg_far")))
typedef uint32_t dnn_far_t;
#define DNN_FAR_ADDR(sym) pgm_get_far_address(sym)
#define DNN_FAR_FLOAT(a) pgm_read_float_far(a)
#define DNN_FAR_I16(a) ((int16_t)pgm_read_word_far(a))
#else
#define PROGMEM
#define DNN_PGM_FLOAT(p) (*(const float *)(p))
#define DNN_PGM_I8(p) (*(const int8_t *)(p))
#define DNN_PGM_I16(p) (*(const int16_t *)(p))
#define DNN_PGM_I32(p) (*(const int32_t *)(p))
#define DNN_PGM_U32(p) (*(const uint32_t *)(p))
#define DNN_PGM_COPY(dst, src, n) memcpy((dst), (src), (n))
#define DNN_PGM_FAR
typedef uintptr_t dnn_far_t;
#define DNN_FAR_ADDR(sym) ((uintptr_t)(sym))
#define DNN_FAR_FLOAT(a) (*(const float *)(a))
#define DNN_FAR_I16(a) (*(const int16_t *)(a))
#endif

enum { DNN_ACT_LINEAR = 0, DNN_ACT_ELU = 1, DNN_ACT_TANH = 2, DNN_ACT_RAW = 3 };
/* weight formats (dnn_qlayer_t.bits): int8, int16, int16 without the low x low byte products */
enum { DNN_W8 = 8, DNN_W16 = 16, DNN_W16_HI = 15 };

/* A fixed-point dense layer: acc_i = b_i + sum_j W_ij x_j, the row's accumulator holding
 * facc[i] fractional bits; the output is int16 with out_frac fractional bits (LINEAR, ELU), Q14
 * (TANH), or the int32 accumulator itself (RAW). w: groups of four rows (padded), each its four
 * biases with the offsets' corrections (uint32, modulo 2^32) then its weights offset binary
 * (W + 2^(bits-1)), column by column (dnn_cpg.c). */
typedef struct {
    const uint8_t *w;
    const int8_t *facc; /* rows */
    uint8_t rows, cols, act, out_frac, bits; /* bits: DNN_W8, DNN_W16, DNN_W16_HI */
} dnn_qlayer_t;

#endif
