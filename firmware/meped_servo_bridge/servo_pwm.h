/* The eight SG90 servos' PWM on the Arduino Mega 2560, shared by both sketches (this folder's
 * meped_servo_bridge and ../meped_dnn_cpg, whose Makefile puts this folder on the include path).
 *
 * Timers 3, 4, 5 in fast PWM with TOP = ICRn (mode 14), prescaler 8 -> 0.5 us ticks, 20 ms period.
 * Until servo_pwm_write() is first called the compare outputs stay disconnected and the pins low
 * (servos limp); from then on OCRnx, double-buffered in mode 14, takes each new width at the start of
 * the next period, and the timers keep producing the last pulses (the servos hold) between writes.
 * Pulse widths: servo_config.h (centre, sign, us per rad, limits); angles in 1e-4 rad (protocol.py).
 */
#ifndef MEPED_SERVO_PWM_H
#define MEPED_SERVO_PWM_H

#include <avr/io.h>
#include <stdbool.h>
#include <stdint.h>

#include "servo_config.h"

/* Output-compare registers of the 8 PWM channels, in joint order (servo_config.h). */
static volatile uint16_t *const SERVO_PWM_OCR[8] = {&OCR3A, &OCR3B, &OCR3C, &OCR4A,
                                                    &OCR4B, &OCR4C, &OCR5A, &OCR5B};
static bool servo_pwm_outputs_on = false;

static void servo_pwm_setup(void) {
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

/* SERVO_US_PER_RAD as 0.5 us timer ticks per 1e-4 rad count, times 2^16 and rounded (8349 for 637 us/rad): a
 * 16 x 16-bit product a joint instead of a 32-bit division (about 700 cycles on the AVR). */
#define SERVO_TICKS_PER_COUNT_Q16 ((int16_t)((2L * SERVO_US_PER_RAD * 65536L + 5000L) / 10000L))

/* The pulse width in 0.5 us ticks (the timers' OCR unit) for a joint target (1e-4 rad), to the nearest tick. */
static uint16_t servo_pulse_ticks(uint8_t j, int16_t angle_q) {
    int32_t p = (int32_t)angle_q * SERVO_TICKS_PER_COUNT_Q16;
    if (SERVO_SIGN[j] < 0) {
        p = -p;
    }
    int32_t ticks = 2L * SERVO_CENTER_US[j] + ((p + 32768L) >> 16);
    if (ticks < 2L * SERVO_MIN_US) ticks = 2L * SERVO_MIN_US;
    if (ticks > 2L * SERVO_MAX_US) ticks = 2L * SERVO_MAX_US;
    return (uint16_t)ticks;
}

/* Set the eight pulse widths from joint targets (1e-4 rad) and, the first time, connect the outputs. */
static void servo_pwm_write(const int16_t *target) {
    for (uint8_t j = 0; j < 8; ++j) {
        *SERVO_PWM_OCR[j] = servo_pulse_ticks(j, target[j]);
    }
    if (!servo_pwm_outputs_on) {
        TCCR3A |= _BV(COM3A1) | _BV(COM3B1) | _BV(COM3C1);
        TCCR4A |= _BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1);
        TCCR5A |= _BV(COM5A1) | _BV(COM5B1);
        servo_pwm_outputs_on = true;
    }
}

#endif /* MEPED_SERVO_PWM_H */
