/* The DNN-CPG policy (SPEC §2, report Fig. 3.8) in C for the ATmega2560 and for the host.
 *
 * One control step, as meped_rl.modules.DNNCPG.forward (exact Hopf step, split-tanh complex MLP in
 * real arithmetic, ELU encoders, tanh squash onto the joint ranges), with the motion encoder
 * tabulated:
 *   - the command (dnn_cpg_set_command, when it differs from the one in effect): omega0, mu and the
 *     motion embedding from a table of the motion encoder's outputs over the command box,
 *     multilinear between its nodes (specification: meped_rl/export/c/table.py, MotionTable.encode),
 *     then the Hopf coefficients, the phase increment and the motion embedding's term of the first
 *     complex layer (int16 weights). The next dnn_cpg_step runs on it: a new command changes the
 *     joint targets at the next step;
 *   - the step (dnn_cpg_step): the exact Hopf step (one float radius shared by all harmonics, a
 *     32-bit phase accumulator, the harmonics r (cos k phi, sin k phi) from a sine table), the
 *     harmonics' term of the first complex layer, the robot-state encoder and the rest of the complex
 *     layers in fixed point: int8 (or int16) weights with a power-of-two scale per output row, int16
 *     activations, 32-bit accumulators (an AVR assembly kernel over a whole layer, four rows per
 *     activation load), tanh and ELU by table with linear interpolation; the last layer has the
 *     squash folded in and yields the joint targets in 1e-4 rad counts (the serial protocol's unit).
 * The model (sizes, layouts, formats, weights, the motion table) is the generated header
 * dnn_cpg_model.h (meped_rl/export/c/render.py). */
#ifndef MEPED_DNN_CPG_H
#define MEPED_DNN_CPG_H

#include <stdint.h>

#include "dnn_cpg_model.h"

#if DNN_CPG_MOTION_DIM > 7
#error "the motion table's interpolation takes at most 7 command values"
#endif

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    /* the command in effect and what the step reads of it */
    float cmd[DNN_CPG_MOTION_DIM];
    float omega0, mu, decay, growth;  /* omega0, mu, exp(-2 mu dt), (1 - exp(-2 mu dt)) / mu */
    uint32_t dphase;                  /* omega0 dt as a fraction of a turn, 2^32 = 2 pi */
    int16_t memb[DNN_CPG_MOTION_EMB]; /* the motion embedding, counts of 2^-DNN_CPG_MEMB_FRAC */
    int32_t c1_bias[DNN_CPG_C1_ROWS]; /* first complex layer: the motion embedding's term */
    /* oscillators: radius (shared by the harmonics) and phase of the first harmonic */
    float radius;
    uint32_t phase;
    uint8_t have_cmd, started;
#if DNN_CPG_OWN_DIM > 0
    /* the first robot layer's terms of the observation's leading DNN_CPG_OWN_DIM values (dnn_cpg_prepare) */
    uint8_t prepared;
    float own_obs[DNN_CPG_OWN_DIM];
    int32_t own_acc[DNN_CPG_OWN_ROWS4];
#endif
} dnn_cpg_t;

/* Restart the oscillators (an episode start: the next step starts on the cycle at phase 0). */
void dnn_cpg_reset(dnn_cpg_t *s);
/* Give the motion command (DNN_CPG_MOTION_DIM values, layout in dnn_cpg_model.h; each value is read at
 * the table's edge beyond it): the next dnn_cpg_step runs on it. Returns 1 when it differed from the
 * command in effect (it was encoded), 0 otherwise. */
uint8_t dnn_cpg_set_command(dnn_cpg_t *s, const float *cmd);
/* One control step: observation (DNN_CPG_OBS_DIM values, layout in dnn_cpg_model.h) -> joint
 * targets in 1e-4 rad (DNN_CPG_ACTION_DIM values). Call dnn_cpg_set_command first (without a
 * command the targets are 0). */
void dnn_cpg_step(dnn_cpg_t *s, const float *obs, int16_t *target_q);
/* Ahead of the next step: the first robot layer's terms of the observation's leading DNN_CPG_OWN_DIM values (the
 * robot's own joint fields, known before the host's frame; only obs[0 .. DNN_CPG_OWN_DIM - 1] is read). The next
 * dnn_cpg_step uses them when its observation begins with the same values (byte for byte) and computes them
 * itself otherwise: its targets are the same either way, to the bit. Nothing to do when DNN_CPG_OWN_DIM is 0. */
void dnn_cpg_prepare(dnn_cpg_t *s, const float *obs);
/* The command in effect (DNN_CPG_MOTION_DIM values): the one the next step runs on. */
void dnn_cpg_command_in_effect(const dnn_cpg_t *s, float *cmd);
/* What the table gave for it: out[0] = omega0 (rad/s), out[1] = mu, out[2 + j] = the motion embedding's
 * j-th value in counts of 2^-DNN_CPG_MEMB_FRAC (2 + DNN_CPG_MOTION_EMB values). */
void dnn_cpg_motion(const dnn_cpg_t *s, float *out);
uint16_t dnn_cpg_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif
