/* See bridge_core.h and meped_rl/bridge/firmware_model.py (the specification). */
#include "bridge_core.h"

#include <string.h>

/* The CRC of each byte value (the reflected polynomial's multiples), in flash on the AVR: one lookup a byte, about 25
 * cycles (two 4-bit lookups took about 100). */
#ifdef __AVR__
#include <avr/pgmspace.h>
#define CRC_ENTRY(i) pgm_read_dword(CRC_TABLE + (i))
#else
#define PROGMEM
#define CRC_ENTRY(i) CRC_TABLE[i]
#endif
static const uint32_t CRC_TABLE[256] PROGMEM = {
    0x00000000UL, 0x77073096UL, 0xEE0E612CUL, 0x990951BAUL, 0x076DC419UL, 0x706AF48FUL, 0xE963A535UL, 0x9E6495A3UL,
    0x0EDB8832UL, 0x79DCB8A4UL, 0xE0D5E91EUL, 0x97D2D988UL, 0x09B64C2BUL, 0x7EB17CBDUL, 0xE7B82D07UL, 0x90BF1D91UL,
    0x1DB71064UL, 0x6AB020F2UL, 0xF3B97148UL, 0x84BE41DEUL, 0x1ADAD47DUL, 0x6DDDE4EBUL, 0xF4D4B551UL, 0x83D385C7UL,
    0x136C9856UL, 0x646BA8C0UL, 0xFD62F97AUL, 0x8A65C9ECUL, 0x14015C4FUL, 0x63066CD9UL, 0xFA0F3D63UL, 0x8D080DF5UL,
    0x3B6E20C8UL, 0x4C69105EUL, 0xD56041E4UL, 0xA2677172UL, 0x3C03E4D1UL, 0x4B04D447UL, 0xD20D85FDUL, 0xA50AB56BUL,
    0x35B5A8FAUL, 0x42B2986CUL, 0xDBBBC9D6UL, 0xACBCF940UL, 0x32D86CE3UL, 0x45DF5C75UL, 0xDCD60DCFUL, 0xABD13D59UL,
    0x26D930ACUL, 0x51DE003AUL, 0xC8D75180UL, 0xBFD06116UL, 0x21B4F4B5UL, 0x56B3C423UL, 0xCFBA9599UL, 0xB8BDA50FUL,
    0x2802B89EUL, 0x5F058808UL, 0xC60CD9B2UL, 0xB10BE924UL, 0x2F6F7C87UL, 0x58684C11UL, 0xC1611DABUL, 0xB6662D3DUL,
    0x76DC4190UL, 0x01DB7106UL, 0x98D220BCUL, 0xEFD5102AUL, 0x71B18589UL, 0x06B6B51FUL, 0x9FBFE4A5UL, 0xE8B8D433UL,
    0x7807C9A2UL, 0x0F00F934UL, 0x9609A88EUL, 0xE10E9818UL, 0x7F6A0DBBUL, 0x086D3D2DUL, 0x91646C97UL, 0xE6635C01UL,
    0x6B6B51F4UL, 0x1C6C6162UL, 0x856530D8UL, 0xF262004EUL, 0x6C0695EDUL, 0x1B01A57BUL, 0x8208F4C1UL, 0xF50FC457UL,
    0x65B0D9C6UL, 0x12B7E950UL, 0x8BBEB8EAUL, 0xFCB9887CUL, 0x62DD1DDFUL, 0x15DA2D49UL, 0x8CD37CF3UL, 0xFBD44C65UL,
    0x4DB26158UL, 0x3AB551CEUL, 0xA3BC0074UL, 0xD4BB30E2UL, 0x4ADFA541UL, 0x3DD895D7UL, 0xA4D1C46DUL, 0xD3D6F4FBUL,
    0x4369E96AUL, 0x346ED9FCUL, 0xAD678846UL, 0xDA60B8D0UL, 0x44042D73UL, 0x33031DE5UL, 0xAA0A4C5FUL, 0xDD0D7CC9UL,
    0x5005713CUL, 0x270241AAUL, 0xBE0B1010UL, 0xC90C2086UL, 0x5768B525UL, 0x206F85B3UL, 0xB966D409UL, 0xCE61E49FUL,
    0x5EDEF90EUL, 0x29D9C998UL, 0xB0D09822UL, 0xC7D7A8B4UL, 0x59B33D17UL, 0x2EB40D81UL, 0xB7BD5C3BUL, 0xC0BA6CADUL,
    0xEDB88320UL, 0x9ABFB3B6UL, 0x03B6E20CUL, 0x74B1D29AUL, 0xEAD54739UL, 0x9DD277AFUL, 0x04DB2615UL, 0x73DC1683UL,
    0xE3630B12UL, 0x94643B84UL, 0x0D6D6A3EUL, 0x7A6A5AA8UL, 0xE40ECF0BUL, 0x9309FF9DUL, 0x0A00AE27UL, 0x7D079EB1UL,
    0xF00F9344UL, 0x8708A3D2UL, 0x1E01F268UL, 0x6906C2FEUL, 0xF762575DUL, 0x806567CBUL, 0x196C3671UL, 0x6E6B06E7UL,
    0xFED41B76UL, 0x89D32BE0UL, 0x10DA7A5AUL, 0x67DD4ACCUL, 0xF9B9DF6FUL, 0x8EBEEFF9UL, 0x17B7BE43UL, 0x60B08ED5UL,
    0xD6D6A3E8UL, 0xA1D1937EUL, 0x38D8C2C4UL, 0x4FDFF252UL, 0xD1BB67F1UL, 0xA6BC5767UL, 0x3FB506DDUL, 0x48B2364BUL,
    0xD80D2BDAUL, 0xAF0A1B4CUL, 0x36034AF6UL, 0x41047A60UL, 0xDF60EFC3UL, 0xA867DF55UL, 0x316E8EEFUL, 0x4669BE79UL,
    0xCB61B38CUL, 0xBC66831AUL, 0x256FD2A0UL, 0x5268E236UL, 0xCC0C7795UL, 0xBB0B4703UL, 0x220216B9UL, 0x5505262FUL,
    0xC5BA3BBEUL, 0xB2BD0B28UL, 0x2BB45A92UL, 0x5CB36A04UL, 0xC2D7FFA7UL, 0xB5D0CF31UL, 0x2CD99E8BUL, 0x5BDEAE1DUL,
    0x9B64C2B0UL, 0xEC63F226UL, 0x756AA39CUL, 0x026D930AUL, 0x9C0906A9UL, 0xEB0E363FUL, 0x72076785UL, 0x05005713UL,
    0x95BF4A82UL, 0xE2B87A14UL, 0x7BB12BAEUL, 0x0CB61B38UL, 0x92D28E9BUL, 0xE5D5BE0DUL, 0x7CDCEFB7UL, 0x0BDBDF21UL,
    0x86D3D2D4UL, 0xF1D4E242UL, 0x68DDB3F8UL, 0x1FDA836EUL, 0x81BE16CDUL, 0xF6B9265BUL, 0x6FB077E1UL, 0x18B74777UL,
    0x88085AE6UL, 0xFF0F6A70UL, 0x66063BCAUL, 0x11010B5CUL, 0x8F659EFFUL, 0xF862AE69UL, 0x616BFFD3UL, 0x166CCF45UL,
    0xA00AE278UL, 0xD70DD2EEUL, 0x4E048354UL, 0x3903B3C2UL, 0xA7672661UL, 0xD06016F7UL, 0x4969474DUL, 0x3E6E77DBUL,
    0xAED16A4AUL, 0xD9D65ADCUL, 0x40DF0B66UL, 0x37D83BF0UL, 0xA9BCAE53UL, 0xDEBB9EC5UL, 0x47B2CF7FUL, 0x30B5FFE9UL,
    0xBDBDF21CUL, 0xCABAC28AUL, 0x53B39330UL, 0x24B4A3A6UL, 0xBAD03605UL, 0xCDD70693UL, 0x54DE5729UL, 0x23D967BFUL,
    0xB3667A2EUL, 0xC4614AB8UL, 0x5D681B02UL, 0x2A6F2B94UL, 0xB40BBE37UL, 0xC30C8EA1UL, 0x5A05DF1BUL, 0x2D02EF8DUL};

uint32_t bridge_crc32_step(uint32_t crc, uint8_t byte) {
    return (crc >> 8) ^ CRC_ENTRY((uint8_t)(crc ^ byte));
}

uint32_t bridge_crc32(const uint8_t *data, uint8_t n) {
    /* CRC-32/ISO-HDLC (zlib's crc32): reflected poly 0xEDB88320, init and final xor 0xFFFFFFFF. */
    uint32_t crc = BRIDGE_CRC32_INIT;
    for (uint8_t i = 0; i < n; ++i) {
        crc = bridge_crc32_step(crc, data[i]);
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
