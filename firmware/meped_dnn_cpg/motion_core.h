/* Motion-command core of the DNN-CPG firmware: the motion-frame parser, the sequence rules and the
 * watchdog (as the joint-target bridge's), the policy's step timing and its observation vector.
 *
 * Plain C99, built for the ATmega2560 and, in the tests, for the host (tests/test_firmware.py checks
 * it against the Python model meped_rl/bridge/firmware_model.py:MotionFirmwareModel, the
 * specification). Frame format: meped_rl/bridge/protocol.py:encode_motion. Sizes, the observation
 * layout and the command ranges come from the C export's dnn_cpg_model.h. */
#ifndef MEPED_MOTION_CORE_H
#define MEPED_MOTION_CORE_H

#include <stdint.h>

#include "bridge_core.h"
#include "dnn_cpg_model.h"

#ifndef DNN_CPG_JOINT_POS_AT
#error "the policy's observation layout has no joint_pos / joint_pos_delta for the Mega to fill in"
#endif
#ifndef DNN_CPG_STANCE
#error "the export's dnn_cpg_model.h does not say whether the firmware has a stance gate: export the policy again"
#endif
#if DNN_CPG_STANCE && (DNN_CPG_STANCE_V_AT >= DNN_CPG_MOTION_DIM || DNN_CPG_STANCE_W_AT >= DNN_CPG_MOTION_DIM || \
                       DNN_CPG_STANCE_STEPS < 1 || DNN_CPG_STANCE_STEPS > 255)
#error "the stance gate's command indices or steps do not fit the policy's command and the blend's byte"
#endif
#if DNN_CPG_ACTION_DIM != BRIDGE_N_JOINTS
#error "the policy's action is not the 8 joint targets the servo outputs drive"
#endif

#ifdef __cplusplus
extern "C" {
#endif

#define MOTION_START 0xA6
/* The motion link's protocol version (meped_rl.bridge.protocol.MOTION_PROTOCOL_VERSION): motion frames and their
 * acks; version 3's ack carries the HC-SR04's echo. Frames of another version are discarded. */
#define MOTION_PROTOCOL_VERSION 3
#define MOTION_ACK_LEN 14 /* protocol.encode_motion_ack */
#define MOTION_ECHO_NONE 0xFFFFu /* no echo measured (none yet, or none within the sensor's timeout) */
#define MOTION_FRAME_LEN (4 + 4 * (DNN_CPG_MOTION_DIM + DNN_CPG_SENSOR_DIM) + 4)
/* The step schedule: the host's frames pace the policy (it sends one every control period, 20 ms). A step is due
 * at a (re)start; when a frame was accepted since the last step and MOTION_STEP_MIN_MS have passed since it (the
 * frame's step follows it at once, whatever the phase of the Mega's clock against the host's); and
 * MOTION_STEP_MAX_MS after the last step when no frame came (on the last frame's values, until the watchdog). */
#define MOTION_STEP_MIN_MS 15UL
#define MOTION_STEP_MAX_MS 25UL
/* A frame's values must be finite and within +-MOTION_VALUE_MAX (meped_rl.bridge.protocol.MOTION_VALUE_MAX), its
 * command values within the export's command ranges (DNN_CPG_CMD_LOW_INIT / DNN_CPG_CMD_HIGH_INIT, when the
 * export records them); a frame that breaks this is dropped as a corrupt one is (no ack, counted in rejected). */
#define MOTION_VALUE_MAX 1e4f

typedef struct {
    uint8_t buf[MOTION_FRAME_LEN]; /* frame being received */
    uint8_t len;
    uint8_t state; /* enum bridge_state */
    uint8_t fresh;   /* a (re)start: the next step restarts the policy, joint change 0 */
    uint8_t pending; /* a frame was accepted since the last step */
    uint16_t last_seq;
    uint16_t echo_us; /* the HC-SR04's last echo (us; MOTION_ECHO_NONE: none), sent in every ack */
    uint32_t last_accept_ms, watchdog_ms, last_step_ms;
    uint32_t crc; /* the CRC-32 register over buf[1 .. len - 1] (the frame's CRC field excluded) */
    int16_t lo[BRIDGE_N_JOINTS], hi[BRIDGE_N_JOINTS];                /* joint ranges, 1e-4 rad */
    int16_t target[BRIDGE_N_JOINTS], prev_target[BRIDGE_N_JOINTS];   /* servo targets, 1e-4 rad */
    float command[DNN_CPG_MOTION_DIM], sensors[DNN_CPG_SENSOR_DIM]; /* from the last accepted frame */
    uint32_t accepted, stale, discarded, restarts, steps, rejected;
    uint8_t stance; /* the stance gate's blend, stance / DNN_CPG_STANCE_STEPS (motion_apply) */
} motion_t;

void motion_init(motion_t *m, const int16_t lo[BRIDGE_N_JOINTS], const int16_t hi[BRIDGE_N_JOINTS],
                 uint32_t watchdog_ms);
/* Feed one received byte; returns the ack length written (0 or MOTION_ACK_LEN). */
uint8_t motion_feed(motion_t *m, uint8_t byte, uint32_t now_ms, uint8_t ack[MOTION_ACK_LEN]);
/* Watchdog: RUN -> HOLD when no frame was accepted for watchdog_ms. */
void motion_tick(motion_t *m, uint32_t now_ms);
/* Whether the policy steps now: RUN, and a (re)start, a frame accepted since the last step and MOTION_STEP_MIN_MS
 * since it, or MOTION_STEP_MAX_MS since it. */
uint8_t motion_step_due(const motion_t *m, uint32_t now_ms);
/* Whether the next step restarts the policy: a RESYNC frame came since the last step, or no step can run before
 * one does (BOOT, HOLD). */
uint8_t motion_restart_next(const motion_t *m);
/* The observation vector (DNN_CPG_OBS_DIM) of the next step: joint_pos the targets, joint_pos_delta their change
 * over the last step (0 when the next step restarts the policy), the sensors of the last accepted frame. */
void motion_observation(const motion_t *m, float *obs);
/* Only the sensor fields of that observation (the last accepted frame's), into an obs that has the rest. */
void motion_sensors(const motion_t *m, float *obs);
/* The policy's targets of the step (1e-4 rad) become the servo targets: through the stance gate (when the export has
 * one, DNN_CPG_STANCE: while the command of the last accepted frame stands, |v| < DNN_CPG_STANCE_SPEED and |w| <
 * DNN_CPG_STANCE_YAW_RATE, the blend steps up by one of DNN_CPG_STANCE_STEPS, otherwise down; at a (re)start's step
 * it is all or nothing as the command stands or not; the targets are blended along its smoothstep into the stand
 * pose, every target 0), then clamped; returns the clamp mask. Specification:
 * meped_rl.bridge.firmware_model.StanceGateSpec (meped_rl.modules.stance.StanceGate in integer arithmetic). */
uint8_t motion_apply(motion_t *m, const int16_t target[BRIDGE_N_JOINTS], uint32_t now_ms);
uint16_t motion_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif
