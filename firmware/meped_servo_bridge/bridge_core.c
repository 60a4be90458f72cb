/* See bridge_core.h and meped_rl/bridge/firmware_model.py (the specification). */
#include "bridge_core.h"

#include <string.h>

/* The CRC of each 4-bit value (the reflected polynomial's multiples): two lookups a byte instead of eight
 * conditional shifts (about 60 cycles a byte on the AVR instead of 150). */
static const uint32_t CRC_NIBBLE[16] = {
    0x00000000UL, 0x1DB71064UL, 0x3B6E20C8UL, 0x26D930ACUL, 0x76DC4190UL, 0x6B6B51F4UL, 0x4DB26158UL, 0x5005713CUL,
    0xEDB88320UL, 0xF00F9344UL, 0xD6D6A3E8UL, 0xCB61B38CUL, 0x9B64C2B0UL, 0x86D3D2D4UL, 0xA00AE278UL, 0xBDBDF21CUL};

uint32_t bridge_crc32(const uint8_t *data, uint8_t n) {
    /* CRC-32/ISO-HDLC (zlib's crc32): reflected poly 0xEDB88320, init and final xor 0xFFFFFFFF. */
    uint32_t crc = 0xFFFFFFFFUL;
    for (uint8_t i = 0; i < n; ++i) {
        crc ^= data[i];
        crc = (crc >> 4) ^ CRC_NIBBLE[crc & 15u];
        crc = (crc >> 4) ^ CRC_NIBBLE[crc & 15u];
    }
    return ~crc;
}

static void put_u32(uint8_t *p, uint32_t v) {
    for (uint8_t k = 0; k < 4; ++k) {
        p[k] = (uint8_t)(v >> (8 * k));
    }
}

static uint32_t get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

void bridge_init(bridge_t *b, const int16_t lo[BRIDGE_N_JOINTS], const int16_t hi[BRIDGE_N_JOINTS],
                 uint32_t watchdog_ms) {
    memset(b, 0, sizeof(*b));
    memcpy(b->lo, lo, sizeof(b->lo));
    memcpy(b->hi, hi, sizeof(b->hi));
    b->watchdog_ms = watchdog_ms;
    b->state = BRIDGE_BOOT;
}

uint16_t bridge_sizeof(void) { return (uint16_t)sizeof(bridge_t); }

void bridge_tick(bridge_t *b, uint32_t now_ms) {
    if (b->state == BRIDGE_RUN && (uint32_t)(now_ms - b->last_accept_ms) >= b->watchdog_ms) {
        b->state = BRIDGE_HOLD;
    }
}

static uint8_t seq_newer(uint16_t seq, uint16_t last) {
    /* RFC 1982 serial-number order on 16 bits. */
    uint16_t d = (uint16_t)(seq - last);
    return d != 0 && d < 0x8000;
}

static uint8_t write_ack(uint8_t ack[BRIDGE_ACK_LEN], uint16_t seq, uint8_t status, uint8_t mask,
                         uint16_t reference) {
    ack[0] = BRIDGE_ACK_START;
    ack[1] = BRIDGE_PROTOCOL_VERSION;
    ack[2] = (uint8_t)(seq & 0xFF);
    ack[3] = (uint8_t)(seq >> 8);
    ack[BRIDGE_ACK_STATUS_AT] = status;
    ack[5] = mask;
    ack[6] = (uint8_t)(reference & 0xFF);
    ack[7] = (uint8_t)(reference >> 8);
    put_u32(ack + 8, bridge_crc32(ack + 1, 7));
    return BRIDGE_ACK_LEN;
}

static uint8_t on_frame(bridge_t *b, uint32_t now_ms, uint8_t ack[BRIDGE_ACK_LEN]) {
    const uint8_t *f = b->buf;
    uint16_t seq = (uint16_t)(f[2] | ((uint16_t)f[3] << 8));
    bridge_tick(b, now_ms);
    /* After boot any sequence number is taken; in RUN and in HOLD only a newer one. */
    if (b->state != BRIDGE_BOOT && !seq_newer(seq, b->last_seq)) {
        b->stale++;
        return write_ack(ack, seq, BRIDGE_ACK_STALE, 0, b->last_seq);
    }
    uint8_t status = (b->state == BRIDGE_RUN) ? BRIDGE_ACK_ACCEPTED : BRIDGE_ACK_RESYNC;
    uint8_t mask = 0;
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) {
        int16_t a = (int16_t)(uint16_t)(f[4 + 2 * j] | ((uint16_t)f[5 + 2 * j] << 8));
        if (a < b->lo[j]) {
            a = b->lo[j];
            mask |= (uint8_t)(1u << j);
        } else if (a > b->hi[j]) {
            a = b->hi[j];
            mask |= (uint8_t)(1u << j);
        }
        b->target[j] = a;
    }
    b->last_seq = seq;
    b->last_accept_ms = now_ms;
    b->state = BRIDGE_RUN;
    b->accepted++;
    return write_ack(ack, seq, status, mask, seq);
}

/* Drop the start byte and resume the scan at the next start byte in the buffer; again while the
 * byte after that start byte is not the version byte. */
static void drop_start(bridge_t *b) {
    do {
        uint8_t i = 1;
        while (i < b->len && b->buf[i] != BRIDGE_CMD_START) {
            ++i;
        }
        b->discarded += i;
        b->len = (uint8_t)(b->len - i);
        memmove(b->buf, b->buf + i, b->len);
    } while (b->len >= 2 && b->buf[1] != BRIDGE_PROTOCOL_VERSION);
}

uint8_t bridge_feed(bridge_t *b, uint8_t byte, uint32_t now_ms, uint8_t ack[BRIDGE_ACK_LEN]) {
    if (b->len == 0 && byte != BRIDGE_CMD_START) {
        b->discarded++;
        return 0;
    }
    b->buf[b->len++] = byte;
    if (b->len == 2 && b->buf[1] != BRIDGE_PROTOCOL_VERSION) {
        drop_start(b); /* a stray start byte, or a frame of another protocol version */
        return 0;
    }
    if (b->len < BRIDGE_CMD_LEN) {
        return 0;
    }
    if (get_u32(b->buf + BRIDGE_CMD_LEN - 4) == bridge_crc32(b->buf + 1, BRIDGE_CMD_LEN - 5)) {
        uint8_t n = on_frame(b, now_ms, ack);
        b->len = 0;
        return n;
    }
    drop_start(b); /* bad CRC */
    return 0;
}
