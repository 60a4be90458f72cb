/* MePed DNN-CPG firmware for the Arduino Mega 2560: the host sends only the motion command.
 *
 * The host streams motion frames over USB serial (115200 baud): the policy's motion command and its
 * IMU readings (orientation, angular velocity, linear acceleration: the observation fields the Mega
 * lacks, meped_rl.bridge.protocol.encode_motion). Every 20 ms the Mega runs the exported DNN-CPG
 * (dnn_cpg.c, model header from recipes/export.py formats=[c]) on them and on its own joint targets
 * (the SG90s give no position feedback: joint_pos is the last target, joint_pos_delta its change
 * over the step) and drives the eight servos. Each valid frame is acknowledged; when none is
 * accepted for 200 ms the watchdog holds the servos at their last targets and stops the policy;
 * the next newer frame restarts it (oscillators from their initial state). Before the first frame
 * the servo outputs stay off.
 *
 * Behaviour: meped_rl/bridge/firmware_model.py (MotionFirmwareModel, the specification), which
 * motion_core.c implements and is tested against; a frame with values the policy must not see (not
 * finite, beyond MOTION_VALUE_MAX, a command outside the export's ranges) is dropped unanswered. A new
 * command is encoded from the export's motion table in dnn_cpg_set_command and the step that follows
 * runs on it. Measured in simavr: the policy (benchmarks/firmware_sim.py) and this whole sketch, serial
 * link and PWM included (benchmarks/firmware_sil.py).
 * Build: `make MODEL_DIR=<export folder>` here (Debian: gcc-avr avr-libc arduino-core-avr arduino-mk).
 */
#include <Arduino.h>
#include <avr/io.h>

#include "dnn_cpg.h"
#include "joint_config.h"
#include "motion_core.h"
#include "servo_config.h"
#include "servo_pwm.h"

static motion_t link_state;
static dnn_cpg_t policy;

void setup() {
    servo_pwm_setup();
    motion_init(&link_state, JOINT_LO_Q, JOINT_HI_Q, BRIDGE_WATCHDOG_MS);
    dnn_cpg_reset(&policy);
    Serial.begin(BRIDGE_BAUD);
}

void loop() {
    uint8_t ack[BRIDGE_ACK_LEN];
    while (Serial.available() > 0) {
        uint8_t n = motion_feed(&link_state, (uint8_t)Serial.read(), millis(), ack);
        if (n > 0) {
            Serial.write(ack, n);
        }
    }
    uint32_t now = millis();
    motion_tick(&link_state, now);
    if (motion_step_due(&link_state, now)) {
        float obs[DNN_CPG_OBS_DIM];
        int16_t target[DNN_CPG_ACTION_DIM];
        if (link_state.fresh) {
            dnn_cpg_reset(&policy);
        }
        dnn_cpg_set_command(&policy, link_state.command);
        motion_observation(&link_state, obs);
        dnn_cpg_step(&policy, obs, target);
        motion_apply(&link_state, target, now);
        servo_pwm_write(link_state.target);
    }
}
