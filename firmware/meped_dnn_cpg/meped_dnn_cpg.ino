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
 * motion_core.c implements and is tested against. Measured in simavr (benchmarks/firmware_sim.py):
 * a command change re-runs the float motion encoder once (about 120 ms for the default core: the
 * servos hold meanwhile); a step costs what ms_per_step reports.
 * Build: `make MODEL_DIR=<export folder>` here (Debian: gcc-avr avr-libc arduino-core-avr arduino-mk).
 */
#include <Arduino.h>
#include <avr/io.h>

#include "dnn_cpg.h"
#include "joint_config.h"
#include "motion_core.h"
#include "servo_config.h"

static motion_t link_state;
static dnn_cpg_t policy;
static bool outputs_on = false;

/* Output-compare registers of the 8 PWM channels, in joint order (servo_config.h). */
static volatile uint16_t *const PWM_OCR[BRIDGE_N_JOINTS] = {&OCR3A, &OCR3B, &OCR3C, &OCR4A,
                                                           &OCR4B, &OCR4C, &OCR5A, &OCR5B};

/* Timers 3, 4, 5: fast PWM with TOP = ICRn (mode 14), prescaler 8 -> 0.5 us ticks, 20 ms period
 * (as ../meped_servo_bridge). */
static void pwm_setup() {
    const uint16_t top = (uint16_t)(F_CPU / 8UL / 50UL - 1UL);
    TCCR3A = _BV(WGM31);
    TCCR3B = _BV(WGM33) | _BV(WGM32) | _BV(CS31);
    ICR3 = top;
    TCCR4A = _BV(WGM41);
    TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS41);
    ICR4 = top;
    TCCR5A = _BV(WGM51);
    TCCR5B = _BV(WGM53) | _BV(WGM52) | _BV(CS51);
    ICR5 = top;
    DDRE |= _BV(PE3) | _BV(PE4) | _BV(PE5);
    DDRH |= _BV(PH3) | _BV(PH4) | _BV(PH5);
    DDRL |= _BV(PL3) | _BV(PL4);
    PORTE &= (uint8_t)~(_BV(PE3) | _BV(PE4) | _BV(PE5));
    PORTH &= (uint8_t)~(_BV(PH3) | _BV(PH4) | _BV(PH5));
    PORTL &= (uint8_t)~(_BV(PL3) | _BV(PL4));
}

static uint16_t pulse_us(uint8_t j, int16_t angle_q) {
    int32_t us = SERVO_CENTER_US[j] + (int32_t)SERVO_SIGN[j] * (int32_t)angle_q * SERVO_US_PER_RAD / 10000L;
    if (us < SERVO_MIN_US) us = SERVO_MIN_US;
    if (us > SERVO_MAX_US) us = SERVO_MAX_US;
    return (uint16_t)us;
}

static void apply_targets() {
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) {
        *PWM_OCR[j] = (uint16_t)(pulse_us(j, link_state.target[j]) * 2U);
    }
    if (!outputs_on) {
        TCCR3A |= _BV(COM3A1) | _BV(COM3B1) | _BV(COM3C1);
        TCCR4A |= _BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1);
        TCCR5A |= _BV(COM5A1) | _BV(COM5B1);
        outputs_on = true;
    }
}

void setup() {
    pwm_setup();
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
        apply_targets();
    }
}
