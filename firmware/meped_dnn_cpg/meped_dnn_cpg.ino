/* MePed DNN-CPG firmware for the Arduino Mega 2560: the host sends only the motion command.
 *
 * The host streams motion frames over USB serial (115200 baud): the policy's motion command and its
 * IMU readings (orientation, angular velocity, linear acceleration: the observation fields the Mega
 * lacks, meped_rl.bridge.protocol.encode_motion), one every 20 ms. On each frame the Mega runs the exported
 * DNN-CPG (dnn_cpg.c, model header from recipes/export.py formats=[c]) on them and on its own joint targets
 * (the SG90s give no position feedback: joint_pos is the last target, joint_pos_delta its change
 * over the step) and drives the eight servos: the host's frames pace the steps (motion_core.h: at least
 * 15 ms apart, 25 ms after the last step when no frame came). Each valid frame is acknowledged; when none is
 * accepted for 200 ms the watchdog holds the servos at their last targets and stops the policy;
 * the next newer frame restarts it (oscillators from their initial state). While the command stands
 * (|v| < 0.012 m/s, |w| < 0.05 rad/s: the export's DNN_CPG_STANCE_*) the stance gate (motion_apply) blends the
 * policy's targets into the stand pose (every target 0) over 0.5 s, and back out at a start; the policy runs on
 * underneath. Before the first frame the servo outputs stay off. The HC-SR04's last echo (every 100 ms) rides in every ack (motion link protocol
 * version 3: meped_rl.bridge.protocol.encode_motion_ack).
 *
 * Behaviour: meped_rl/bridge/firmware_model.py (MotionFirmwareModel, the specification), which
 * motion_core.c implements and is tested against; a frame with values the policy must not see (not
 * finite, beyond MOTION_VALUE_MAX, a command outside the export's ranges) is dropped unanswered. A new
 * command is encoded from the export's motion table in dnn_cpg_set_command and the step that follows
 * runs on it. Between steps the loop computes the next step's terms of the Mega's own joint fields
 * (dnn_cpg_prepare), so a frame's step does less; the targets are the same to the bit. Measured in simavr: the policy (benchmarks/firmware_sim.py) and this whole sketch, serial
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

/* Byte times (at 115200 baud, 87 us) the preparation between steps takes, with margin (about 32 000 cycles, 2 ms,
 * in simavr): it is left to the step when fewer bytes of a frame are still to come. */
#define PREPARE_BYTES 26

static motion_t link_state;
static dnn_cpg_t policy;
static float obs[DNN_CPG_OBS_DIM]; /* the next step's observation; its joint fields filled between steps */
/* what obs's joint fields and the policy's prepared terms are for: the step count and whether the next step
 * restarts the policy */
static uint32_t prepared_steps = 0xFFFFFFFFUL;
static uint8_t prepared_restart;

/* The HC-SR04 ultrasonic range finder, [choose] wired to D12 (PB6: trigger) and D11 (PB5: echo, pin-change
 * interrupt PCINT5). Every SONAR_PERIOD_MS a 10 us trigger pulse; the pin-change interrupt times the echo pulse
 * with micros() (4 us steps, 0.7 mm of range); its width, or MOTION_ECHO_NONE when it has not ended within
 * SONAR_TIMEOUT_US (the sensor holds the echo about 38 ms when nothing answers), goes into every ack. */
#define SONAR_TRIG_BIT _BV(PB6)
#define SONAR_ECHO_BIT _BV(PB5)
#define SONAR_PERIOD_MS 100UL
#define SONAR_TIMEOUT_US 30000UL /* meped_rl.bridge.protocol.ECHO_TIMEOUT_US: 5.1 m there and back */
enum { ECHO_WAIT = 0, ECHO_HIGH = 1, ECHO_ENDED = 2 }; /* since the last trigger */
static volatile uint8_t echo_state;
static volatile uint32_t echo_rise_us, echo_width_us;
static uint32_t sonar_trigger_ms, sonar_trigger_us;
static uint8_t sonar_waiting;

ISR(PCINT0_vect) {
    uint32_t now = micros();
    if (PINB & SONAR_ECHO_BIT) {
        if (echo_state == ECHO_WAIT) {
            echo_rise_us = now;
            echo_state = ECHO_HIGH;
        }
    } else if (echo_state == ECHO_HIGH) {
        echo_width_us = now - echo_rise_us;
        echo_state = ECHO_ENDED;
    }
}

static void sonar_setup(void) {
    DDRB |= SONAR_TRIG_BIT;
    PORTB &= (uint8_t)~SONAR_TRIG_BIT;
    DDRB &= (uint8_t)~SONAR_ECHO_BIT;
    PCMSK0 |= _BV(PCINT5);
    PCICR |= _BV(PCIE0);
}

/* The measurement that ended (or timed out) into link_state.echo_us; the next trigger when it is due. */
static void sonar_poll(void) {
    if (sonar_waiting) {
        if (echo_state == ECHO_ENDED) {
            uint32_t w = echo_width_us;
            link_state.echo_us = (uint16_t)(w < MOTION_ECHO_NONE ? w : MOTION_ECHO_NONE);
            sonar_waiting = 0;
        } else if ((uint32_t)(micros() - sonar_trigger_us) > SONAR_TIMEOUT_US) {
            link_state.echo_us = MOTION_ECHO_NONE;
            sonar_waiting = 0;
        }
    }
    uint32_t now = millis();
    if (!sonar_waiting && (uint32_t)(now - sonar_trigger_ms) >= SONAR_PERIOD_MS) {
        echo_state = ECHO_WAIT; /* from here a falling edge counts only after a rising one */
        PORTB |= SONAR_TRIG_BIT;
        delayMicroseconds(10);
        PORTB &= (uint8_t)~SONAR_TRIG_BIT;
        sonar_trigger_ms = now;
        sonar_trigger_us = micros();
        sonar_waiting = 1;
    }
}

/* Whether obs's joint fields and the prepared terms are the next step's. */
static uint8_t prepared(void) {
    return link_state.steps == prepared_steps && motion_restart_next(&link_state) == prepared_restart;
}

void setup() {
    servo_pwm_setup();
    motion_init(&link_state, JOINT_LO_Q, JOINT_HI_Q, BRIDGE_WATCHDOG_MS);
    dnn_cpg_reset(&policy);
    sonar_setup();
    Serial.begin(BRIDGE_BAUD);
}

void loop() {
    uint8_t ack[MOTION_ACK_LEN];
    sonar_poll();
    int c;
    while ((c = Serial.read()) >= 0) { /* -1: nothing received (one call a byte, not two with available()) */
        uint8_t n = motion_feed(&link_state, (uint8_t)c, millis(), ack);
        if (n > 0) {
            Serial.write(ack, n);
        }
    }
    uint32_t now = millis();
    motion_tick(&link_state, now);
    if (motion_step_due(&link_state, now)) {
        int16_t target[DNN_CPG_ACTION_DIM];
        if (link_state.fresh) {
            dnn_cpg_reset(&policy);
        }
        dnn_cpg_set_command(&policy, link_state.command);
        if (prepared()) {
            motion_sensors(&link_state, obs);
        } else {
            motion_observation(&link_state, obs);
        }
        dnn_cpg_step(&policy, obs, target);
        motion_apply(&link_state, target, now);
        servo_pwm_write(link_state.target);
    } else if (!prepared() && (link_state.len == 0 || MOTION_FRAME_LEN - link_state.len > PREPARE_BYTES)) {
        /* between steps, when it ends before the frame being received does: the next step's joint fields (the
         * Mega's targets) and the policy's terms of them */
        motion_observation(&link_state, obs);
        dnn_cpg_prepare(&policy, obs);
        prepared_steps = link_state.steps;
        prepared_restart = motion_restart_next(&link_state);
    }
}
