/* Servo wiring and calibration of the MePed (edit per robot; not generated).
 *
 * Joint j (ACTUATOR_NAMES order: FR_hip, FR_knee, BR_hip, BR_knee, FL_hip, FL_knee, BL_hip, BL_knee)
 * drives PWM channel j, generated in hardware by the ATmega2560's 16-bit timers (jitter-free, no
 * interrupt load, no Servo library needed):
 *   j : 0     1     2     3     4     5     6      7
 *   OC: 3A    3B    3C    4A    4B    4C    5A     5B
 *   pin D5    D2    D3    D6    D7    D8    D46    D45   (servo headers of the Sensor Shield V2)
 *
 * Pulse width for a joint target a (rad): SERVO_CENTER_US[j] + SERVO_SIGN[j] * a * SERVO_US_PER_RAD,
 * limited to [SERVO_MIN_US, SERVO_MAX_US]. SG90: about 500..2500 us over 180 degrees, i.e.
 * 2000 us / pi rad = 637 us/rad; SERVO_CENTER_US is the pulse at which the joint sits at 0 rad in the
 * MJCF convention (calibrate each servo horn), SERVO_SIGN flips servos mounted mirrored.
 */
#ifndef MEPED_SERVO_CONFIG_H
#define MEPED_SERVO_CONFIG_H

#include <stdint.h>

#define BRIDGE_BAUD 115200UL
#define SERVO_US_PER_RAD 637L
#define SERVO_MIN_US 500
#define SERVO_MAX_US 2500

static const int16_t SERVO_CENTER_US[8] = {1500, 1500, 1500, 1500, 1500, 1500, 1500, 1500};
static const int8_t SERVO_SIGN[8] = {1, 1, 1, 1, -1, -1, -1, -1};

#endif
