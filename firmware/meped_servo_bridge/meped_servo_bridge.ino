/* MePed servo bridge for the Arduino Mega 2560.
 *
 * Receives joint-target frames from the policy computer over USB serial (115200 baud), clamps them
 * to the joint ranges, drives the eight SG90 servos and answers each valid frame with an ack.
 * When no frame is accepted for 200 ms the watchdog holds the servos at their last targets until
 * a fresh frame (a sequence number newer than the last accepted one) arrives. Before the first
 * frame the servo outputs stay off.
 *
 * Frame format and behaviour: meped_rl/bridge/protocol.py and meped_rl/bridge/firmware_model.py
 * (the specification); bridge_core.c implements them and is tested against that model on the host.
 * Build: `make` in this folder (Debian: gcc-avr avr-libc arduino-core-avr arduino-mk).
 */
#include <Arduino.h>
#include <avr/io.h>

#include "bridge_core.h"
#include "joint_config.h"
#include "servo_config.h"

static bridge_t bridge;
static bool outputs_on = false;

/* Output-compare registers of the 8 PWM channels, in joint order (see servo_config.h). */
static volatile uint16_t *const PWM_OCR[BRIDGE_N_JOINTS] = {&OCR3A, &OCR3B, &OCR3C, &OCR4A,
                                                           &OCR4B, &OCR4C, &OCR5A, &OCR5B};

/* Timers 3, 4, 5: fast PWM with TOP = ICRn (mode 14), prescaler 8 -> 0.5 us ticks, 20 ms period. */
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
    /* Pins as outputs, driven low while the compare outputs are disconnected (servos limp). */
    DDRE |= _BV(PE3) | _BV(PE4) | _BV(PE5);
    DDRH |= _BV(PH3) | _BV(PH4) | _BV(PH5);
    DDRL |= _BV(PL3) | _BV(PL4);
    PORTE &= (uint8_t)~(_BV(PE3) | _BV(PE4) | _BV(PE5));
    PORTH &= (uint8_t)~(_BV(PH3) | _BV(PH4) | _BV(PH5));
    PORTL &= (uint8_t)~(_BV(PL3) | _BV(PL4));
}

/* Connect the compare outputs (non-inverting): pulses start at the next timer period. */
static void pwm_outputs_on() {
    TCCR3A |= _BV(COM3A1) | _BV(COM3B1) | _BV(COM3C1);
    TCCR4A |= _BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1);
    TCCR5A |= _BV(COM5A1) | _BV(COM5B1);
    outputs_on = true;
}

static uint16_t pulse_us(uint8_t j, int16_t angle_q) {
    int32_t us = SERVO_CENTER_US[j] + (int32_t)SERVO_SIGN[j] * (int32_t)angle_q * SERVO_US_PER_RAD / 10000L;
    if (us < SERVO_MIN_US) us = SERVO_MIN_US;
    if (us > SERVO_MAX_US) us = SERVO_MAX_US;
    return (uint16_t)us;
}

/* OCRnx is double-buffered in mode 14: a new width takes effect at the start of the next period. */
static void apply_targets() {
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) {
        *PWM_OCR[j] = (uint16_t)(pulse_us(j, bridge.target[j]) * 2U);
    }
    if (!outputs_on) {
        pwm_outputs_on();
    }
}

void setup() {
    pwm_setup();
    bridge_init(&bridge, JOINT_LO_Q, JOINT_HI_Q, BRIDGE_WATCHDOG_MS);
    Serial.begin(BRIDGE_BAUD);
}

void loop() {
    uint8_t ack[BRIDGE_ACK_LEN];
    while (Serial.available() > 0) {
        uint8_t n = bridge_feed(&bridge, (uint8_t)Serial.read(), millis(), ack);
        if (n > 0) {
            Serial.write(ack, n);
            if (ack[BRIDGE_ACK_STATUS_AT] != BRIDGE_ACK_STALE) {
                apply_targets();
            }
        }
    }
    /* HOLD needs no action: the timers keep producing the last pulses, so the servos hold position. */
    bridge_tick(&bridge, millis());
}
