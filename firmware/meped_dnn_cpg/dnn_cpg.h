/* The DNN-CPG policy (SPEC §2, report Fig. 3.8) in C for the ATmega2560 and for the host.
 *
 * One control step, as meped_rl.modules.DNNCPG.forward (exact Hopf step, split-tanh complex MLP in
 * real arithmetic, ELU encoders, tanh squash onto the joint ranges):
 *   - motion encoder (float, PROGMEM weights): run only when the command changes; gives omega0, mu,
 *     the motion embedding, and from them the Hopf rotation / decay coefficients and the motion
 *     embedding's contribution to the first complex layer (a per-command bias). omega0 must be
 *     float-exact: the oscillator phase integrates it over thousands of steps;
 *   - every step: the exact Hopf step (float, n oscillators), then the robot-state encoder and the
 *     complex layers in fixed point: int8 (or int16) weights with a power-of-two scale per output
 *     row, int16 activations, int32 accumulators (an AVR assembly multiply-accumulate), tanh and
 *     ELU by table with linear interpolation; the last layer has the squash folded in and yields
 *     the joint targets in 1e-4 rad counts (the serial protocol's unit).
 * The model (sizes, layouts, formats, weights) is the generated header dnn_cpg_model.h
 * (meped_rl/export/c_export.py). */
#ifndef MEPED_DNN_CPG_H
#define MEPED_DNN_CPG_H

#include <stdint.h>

#include "dnn_cpg_model.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    float cmd[DNN_CPG_MOTION_DIM];       /* command the cached motion terms belong to */
    float omega0, mu;                    /* motion encoder outputs */
    float decay, growth;                 /* exp(-2 mu dt), (1 - exp(-2 mu dt)) / mu */
    float rot_c[DNN_CPG_N_OSC], rot_s[DNN_CPG_N_OSC]; /* cos, sin of k omega0 dt */
    float z[DNN_CPG_N_OSC][2];           /* oscillator state (x, y) */
    int32_t c1_bias[DNN_CPG_C1_ROWS];    /* first complex layer: bias + motion-embedding term */
    uint8_t have_cmd, started;
} dnn_cpg_t;

/* Restart the oscillators (an episode start: the first step uses the on-cycle initial state). */
void dnn_cpg_reset(dnn_cpg_t *s);
/* Set the motion command (DNN_CPG_MOTION_DIM values, layout in dnn_cpg_model.h); the motion encoder
 * runs only when it differs from the last one. */
void dnn_cpg_set_command(dnn_cpg_t *s, const float *cmd);
/* One control step: observation (DNN_CPG_OBS_DIM values, layout in dnn_cpg_model.h) -> joint
 * targets in 1e-4 rad (DNN_CPG_ACTION_DIM values). Call dnn_cpg_set_command first. */
void dnn_cpg_step(dnn_cpg_t *s, const float *obs, int16_t *target_q);
uint16_t dnn_cpg_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif
