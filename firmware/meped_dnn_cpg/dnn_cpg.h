/* The DNN-CPG policy (SPEC §2, report Fig. 3.8) in C for the ATmega2560 and for the host.
 *
 * One control step, as meped_rl.modules.DNNCPG.forward (exact Hopf step, split-tanh complex MLP in
 * real arithmetic, ELU encoders, tanh squash onto the joint ranges):
 *   - motion encoder (float, PROGMEM weights): command -> omega0, mu, the motion embedding, and
 *     from them the Hopf coefficients, the phase increment and the motion embedding's contribution
 *     to the first complex layer (a per-command bias). omega0 must be float-exact: the oscillator
 *     phase integrates it over thousands of steps. It runs in the background, a bounded slice per
 *     control period (dnn_cpg_background, after the step): a new command takes effect
 *     DNN_CPG_ENCODER_SLICES steps later, the CPG running on the previous one meanwhile
 *     (specification: meped_rl/bridge/firmware_model.py:MotionEncoderSchedule). Only a (re)start
 *     encodes at once, in its first step;
 *   - between steps (dnn_cpg_background, after the step): the next step's exact Hopf step (one
 *     float radius shared by all harmonics, a 32-bit phase accumulator, the harmonics
 *     r (cos k phi, sin k phi) from a sine table) and the harmonics' term of the first complex
 *     layer, which does not depend on the observation;
 *   - the step: the robot-state encoder and the rest of the complex layers in fixed point: int8 (or
 *     int16) weights with a power-of-two scale per output row, int16 activations, 32-bit
 *     accumulators (an AVR assembly kernel over a whole layer, four rows per activation load),
 *     tanh and ELU by table with linear interpolation; the last layer has the squash folded in
 *     and yields the joint targets in 1e-4 rad counts (the serial protocol's unit).
 * The model (sizes, layouts, formats, weights) is the generated header dnn_cpg_model.h
 * (meped_rl/export/c/render.py). */
#ifndef MEPED_DNN_CPG_H
#define MEPED_DNN_CPG_H

#include <stdint.h>

#include "dnn_cpg_model.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    /* the command in effect and what the step reads of it */
    float cmd[DNN_CPG_MOTION_DIM];
    float mu, decay, growth;          /* mu, exp(-2 mu dt), (1 - exp(-2 mu dt)) / mu */
    uint32_t dphase;                  /* omega0 dt as a fraction of a turn, 2^32 = 2 pi */
    int32_t c1_bias[DNN_CPG_C1_ROWS]; /* first complex layer: the motion embedding's term */
    int32_t c1_pre[DNN_CPG_C1_ROWS];  /* ... and the next step's harmonics' term with the bias */
    /* oscillators: radius (shared by the harmonics) and phase of the first harmonic */
    float radius;
    uint32_t phase;
    /* the background motion encoder: the last command given, the one being encoded, where it is */
    float latest[DNN_CPG_MOTION_DIM], enc_cmd[DNN_CPG_MOTION_DIM];
    float enc_a[DNN_CPG_MAX_FWIDTH], enc_b[DNN_CPG_MAX_FWIDTH];
    float enc_mu, enc_decay, enc_growth;
    uint32_t enc_dphase;
    int16_t enc_memb[DNN_CPG_MOTION_EMB];
    int32_t enc_c1_bias[DNN_CPG_C1_ROWS];
    uint8_t enc_layer, enc_row, encoding;
    uint8_t have_cmd, have_latest, started, prepared;
} dnn_cpg_t;

/* Restart the oscillators (an episode start: the next step uses the on-cycle initial state and
 * encodes the latest command first if it is not the one in effect). */
void dnn_cpg_reset(dnn_cpg_t *s);
/* Give the motion command (DNN_CPG_MOTION_DIM values, layout in dnn_cpg_model.h). A command that
 * differs from the one in effect is encoded by dnn_cpg_background (when the encoder is busy, the latest
 * command is encoded next). */
void dnn_cpg_set_command(dnn_cpg_t *s, const float *cmd);
/* One control step: observation (DNN_CPG_OBS_DIM values, layout in dnn_cpg_model.h) -> joint
 * targets in 1e-4 rad (DNN_CPG_ACTION_DIM values). Call dnn_cpg_set_command first. */
void dnn_cpg_step(dnn_cpg_t *s, const float *obs, int16_t *target_q);
/* The work between two steps (call once per control period, after the step): one slice of the
 * motion encoder when a command is being encoded (1 when it took effect: from the next step on),
 * then the next step's Hopf step and the harmonics' term of the first complex layer (which
 * dnn_cpg_step does itself when this was not called). */
uint8_t dnn_cpg_background(dnn_cpg_t *s);
/* The command in effect (DNN_CPG_MOTION_DIM values): the one the next step runs on. */
void dnn_cpg_command_in_effect(const dnn_cpg_t *s, float *cmd);
uint16_t dnn_cpg_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif
