/* See bridge_core.h and meped_rl/bridge/firmware_model.py (the specification). */
#include "bridge_core.h"

#include <string.h>

uint16_t bridge_crc16(const uint8_t *data, uint8_t n) {
    /* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor. */
    uint16_t crc = 0xFFFF;
    for (uint8_t i = 0; i < n; ++i) {
        crc ^= (uint16_t)data[i] << 8;
        for (uint8_t k = 0; k < 8; ++k) {
            crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
        }
    }
    return crc;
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

static uint8_t write_ack(uint8_t ack[BRIDGE_ACK_LEN], uint16_t seq, uint8_t status, uint8_t mask) {
    ack[0] = BRIDGE_ACK_START;
    ack[1] = (uint8_t)(seq & 0xFF);
    ack[2] = (uint8_t)(seq >> 8);
    ack[3] = status;
    ack[4] = mask;
    uint16_t crc = bridge_crc16(ack + 1, 4);
    ack[5] = (uint8_t)(crc & 0xFF);
    ack[6] = (uint8_t)(crc >> 8);
    return BRIDGE_ACK_LEN;
}

static uint8_t on_frame(bridge_t *b, uint32_t now_ms, uint8_t ack[BRIDGE_ACK_LEN]) {
    const uint8_t *f = b->buf;
    uint16_t seq = (uint16_t)(f[1] | ((uint16_t)f[2] << 8));
    uint8_t status;
    bridge_tick(b, now_ms);
    if (b->state == BRIDGE_RUN) {
        if (!seq_newer(seq, b->last_seq)) {
            b->stale++;
            return write_ack(ack, seq, BRIDGE_ACK_STALE, 0);
        }
        status = BRIDGE_ACK_ACCEPTED;
    } else {
        status = BRIDGE_ACK_RESYNC;
    }
    uint8_t mask = 0;
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) {
        int16_t a = (int16_t)(uint16_t)(f[3 + 2 * j] | ((uint16_t)f[4 + 2 * j] << 8));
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
    return write_ack(ack, seq, status, mask);
}

uint8_t bridge_feed(bridge_t *b, uint8_t byte, uint32_t now_ms, uint8_t ack[BRIDGE_ACK_LEN]) {
    if (b->len == 0 && byte != BRIDGE_CMD_START) {
        b->discarded++;
        return 0;
    }
    b->buf[b->len++] = byte;
    if (b->len < BRIDGE_CMD_LEN) {
        return 0;
    }
    uint16_t crc = (uint16_t)(b->buf[BRIDGE_CMD_LEN - 2] | ((uint16_t)b->buf[BRIDGE_CMD_LEN - 1] << 8));
    if (crc == bridge_crc16(b->buf + 1, BRIDGE_CMD_LEN - 3)) {
        uint8_t n = on_frame(b, now_ms, ack);
        b->len = 0;
        return n;
    }
    /* Bad CRC: drop the start byte and resume the scan at the next start byte in the buffer. */
    uint8_t i = 1;
    while (i < b->len && b->buf[i] != BRIDGE_CMD_START) {
        ++i;
    }
    b->discarded += i;
    b->len = (uint8_t)(b->len - i);
    memmove(b->buf, b->buf + i, b->len);
    return 0;
}
