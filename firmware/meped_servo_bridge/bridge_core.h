/* Serial-bridge core of the MePed servo firmware: frame parser, CRC, clamping, watchdog.
 *
 * Plain C99 with no Arduino dependency, so the same file is compiled for the ATmega2560 and, in the
 * tests, for the host (tests/test_firmware.py drives it through ctypes and checks it byte for
 * byte against the Python model meped_rl/bridge/firmware_model.py, which specifies the behaviour).
 * Wire format: see meped_rl/bridge/protocol.py (protocol version 2: 24-byte command frame, 12-byte
 * ack frame, each with a version byte after the start byte and a CRC-32).
 */
#ifndef MEPED_BRIDGE_CORE_H
#define MEPED_BRIDGE_CORE_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define BRIDGE_N_JOINTS 8
#define BRIDGE_PROTOCOL_VERSION 2
#define BRIDGE_CMD_START 0xA5
#define BRIDGE_ACK_START 0x5A
#define BRIDGE_CMD_LEN 24
#define BRIDGE_ACK_LEN 12
#define BRIDGE_ACK_STATUS_AT 4 /* offset of the status byte in an ack frame */
#define BRIDGE_WATCHDOG_MS 200UL

enum bridge_state { BRIDGE_BOOT = 0, BRIDGE_RUN = 1, BRIDGE_HOLD = 2 };
enum bridge_ack_status { BRIDGE_ACK_ACCEPTED = 0, BRIDGE_ACK_RESYNC = 1, BRIDGE_ACK_STALE = 2 };

typedef struct {
    uint8_t buf[BRIDGE_CMD_LEN]; /* frame being received: buf[0] a start byte, buf[1] the version */
    uint8_t len;
    uint8_t state;               /* enum bridge_state */
    uint16_t last_seq;           /* sequence number of the last accepted frame */
    uint32_t last_accept_ms;     /* millis() when it was accepted */
    uint32_t watchdog_ms;
    int16_t lo[BRIDGE_N_JOINTS]; /* joint ranges, 1e-4 rad counts */
    int16_t hi[BRIDGE_N_JOINTS];
    int16_t target[BRIDGE_N_JOINTS]; /* current servo targets, 1e-4 rad counts */
    uint32_t accepted, stale, discarded;
} bridge_t;

uint32_t bridge_crc32(const uint8_t *data, uint8_t n);
/* The CRC-32 byte by byte: the register starts at BRIDGE_CRC32_INIT, takes each byte with bridge_crc32_step, and
 * its complement is bridge_crc32's value. */
#define BRIDGE_CRC32_INIT 0xFFFFFFFFUL
uint32_t bridge_crc32_step(uint32_t crc, uint8_t byte);
void bridge_init(bridge_t *b, const int16_t lo[BRIDGE_N_JOINTS], const int16_t hi[BRIDGE_N_JOINTS],
                 uint32_t watchdog_ms);
/* Feed one received byte at time now_ms. Returns the number of bytes written to ack (0 or
 * BRIDGE_ACK_LEN): a complete frame with the version byte and a valid CRC is answered, anything
 * else is not. */
uint8_t bridge_feed(bridge_t *b, uint8_t byte, uint32_t now_ms, uint8_t ack[BRIDGE_ACK_LEN]);
/* Watchdog: RUN -> HOLD when no frame was accepted for watchdog_ms. Call every loop(). */
void bridge_tick(bridge_t *b, uint32_t now_ms);
/* Size of bridge_t, for the host tests. */
uint16_t bridge_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif
