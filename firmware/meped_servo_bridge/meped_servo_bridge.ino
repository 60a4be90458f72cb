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
#include "servo_pwm.h"

static bridge_t bridge;

void setup() {
    servo_pwm_setup();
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
                servo_pwm_write(bridge.target);
            }
        }
    }
    /* HOLD needs no action: the timers keep producing the last pulses, so the servos hold position. */
    bridge_tick(&bridge, millis());
}
