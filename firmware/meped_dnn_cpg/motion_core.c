/* See motion_core.h and meped_rl/bridge/firmware_model.py:MotionFirmwareModel (the specification). */
#include "motion_core.h"

#include <string.h>

static const uint8_t SENSOR_OBS_INDEX[DNN_CPG_SENSOR_DIM + 1] = DNN_CPG_SENSOR_OBS_INDEX_INIT;
#ifdef DNN_CPG_CMD_LOW_INIT
static const float CMD_LOW[DNN_CPG_MOTION_DIM] = DNN_CPG_CMD_LOW_INIT;
static const float CMD_HIGH[DNN_CPG_MOTION_DIM] = DNN_CPG_CMD_HIGH_INIT;
#endif

void motion_init(motion_t *m, const int16_t lo[BRIDGE_N_JOINTS], const int16_t hi[BRIDGE_N_JOINTS],
                 uint32_t watchdog_ms) {
    memset(m, 0, sizeof(*m));
    memcpy(m->lo, lo, sizeof(m->lo));
    memcpy(m->hi, hi, sizeof(m->hi));
    m->watchdog_ms = watchdog_ms;
    m->state = BRIDGE_BOOT;
    m->echo_us = MOTION_ECHO_NONE;
}

uint16_t motion_sizeof(void) { return (uint16_t)sizeof(motion_t); }

void motion_tick(motion_t *m, uint32_t now_ms) {
    if (m->state == BRIDGE_RUN && (uint32_t)(now_ms - m->last_accept_ms) >= m->watchdog_ms) {
        m->state = BRIDGE_HOLD;
    }
}

static uint8_t seq_newer(uint16_t seq, uint16_t last) {
    uint16_t d = (uint16_t)(seq - last);
    return d != 0 && d < 0x8000;
}

/* protocol.encode_motion_ack: start, version, seq, status, 0, reference, the echo, CRC-32 */
static uint8_t write_ack(const motion_t *m, uint8_t ack[MOTION_ACK_LEN], uint16_t seq, uint8_t status,
                         uint16_t reference) {
    ack[0] = BRIDGE_ACK_START;
    ack[1] = MOTION_PROTOCOL_VERSION;
    ack[2] = (uint8_t)(seq & 0xFF);
    ack[3] = (uint8_t)(seq >> 8);
    ack[BRIDGE_ACK_STATUS_AT] = status;
    ack[5] = 0;
    ack[6] = (uint8_t)(reference & 0xFF);
    ack[7] = (uint8_t)(reference >> 8);
    ack[8] = (uint8_t)(m->echo_us & 0xFF);
    ack[9] = (uint8_t)(m->echo_us >> 8);
    uint32_t crc = bridge_crc32(ack + 1, 9);
    for (uint8_t k = 0; k < 4; ++k) {
        ack[10 + k] = (uint8_t)(crc >> (8 * k));
    }
    return MOTION_ACK_LEN;
}

/* Whether a frame's values may reach the policy (motion_core.h; the model's protocol.check_motion_values):
 * every value finite and within +-MOTION_VALUE_MAX (a NaN fails both comparisons), each command value within
 * its range, compared as the float32 the frame carries. */
static uint8_t values_ok(const uint8_t *values) {
    union {
        float f;
        uint32_t u;
    } max = {MOTION_VALUE_MAX};
    for (uint8_t k = 0; k < DNN_CPG_MOTION_DIM + DNN_CPG_SENSOR_DIM; ++k) {
        float v;
        uint32_t bits;
        memcpy(&v, values + 4 * k, sizeof(v));
        memcpy(&bits, values + 4 * k, sizeof(bits));
        /* |v| <= MOTION_VALUE_MAX as the magnitude's bits (IEEE order; NaN and inf compare above) */
        if ((bits & 0x7FFFFFFFUL) > max.u) {
            return 0;
        }
#ifdef DNN_CPG_CMD_LOW_INIT
        if (k < DNN_CPG_MOTION_DIM && !(v >= CMD_LOW[k] && v <= CMD_HIGH[k])) {
            return 0;
        }
#endif
    }
    return 1;
}

static uint8_t on_frame(motion_t *m, uint32_t now_ms, uint8_t ack[MOTION_ACK_LEN]) {
    uint16_t seq = (uint16_t)(m->buf[2] | ((uint16_t)m->buf[3] << 8));
    if (!values_ok(m->buf + 4)) { /* dropped as a corrupt frame: no ack, the watchdog not fed */
        m->rejected++;
        return 0;
    }
    motion_tick(m, now_ms);
    if (m->state != BRIDGE_BOOT && !seq_newer(seq, m->last_seq)) {
        m->stale++;
        return write_ack(m, ack, seq, BRIDGE_ACK_STALE, m->last_seq);
    }
    uint8_t status = (m->state == BRIDGE_RUN) ? BRIDGE_ACK_ACCEPTED : BRIDGE_ACK_RESYNC;
    memcpy(m->command, m->buf + 4, sizeof(m->command)); /* float32 little-endian, as the AVR and x86 */
    memcpy(m->sensors, m->buf + 4 + sizeof(m->command), sizeof(m->sensors));
    if (status == BRIDGE_ACK_RESYNC) {
        m->fresh = 1;
        m->restarts++;
    }
    m->pending = 1;
    m->last_seq = seq;
    m->last_accept_ms = now_ms;
    m->state = BRIDGE_RUN;
    m->accepted++;
    return write_ack(m, ack, seq, status, seq);
}

/* Drop the start byte and resume at the next start byte; again while the byte after it is not the
 * version byte (the joint-target bridge's resynchronisation, bridge_core.c). The CRC register is then
 * computed again over what is kept. */
static void drop_start(motion_t *m) {
    do {
        uint8_t i = 1;
        while (i < m->len && m->buf[i] != MOTION_START) {
            ++i;
        }
        m->discarded += i;
        m->len = (uint8_t)(m->len - i);
        memmove(m->buf, m->buf + i, m->len);
    } while (m->len >= 2 && m->buf[1] != MOTION_PROTOCOL_VERSION);
    m->crc = BRIDGE_CRC32_INIT;
    for (uint8_t i = 1; i < m->len && i < MOTION_FRAME_LEN - 4; ++i) {
        m->crc = bridge_crc32_step(m->crc, m->buf[i]);
    }
}

/* The CRC is taken byte by byte as the frame comes in, so the byte that completes a frame costs no more than the
 * others (a whole frame's CRC at its end costs about 3000 cycles). */
uint8_t motion_feed(motion_t *m, uint8_t byte, uint32_t now_ms, uint8_t ack[MOTION_ACK_LEN]) {
    if (m->len == 0) {
        if (byte != MOTION_START) {
            m->discarded++;
            return 0;
        }
        m->crc = BRIDGE_CRC32_INIT;
    } else if (m->len < MOTION_FRAME_LEN - 4) {
        m->crc = bridge_crc32_step(m->crc, byte);
    }
    m->buf[m->len++] = byte;
    if (m->len == 2 && m->buf[1] != MOTION_PROTOCOL_VERSION) {
        drop_start(m);
        return 0;
    }
    if (m->len < MOTION_FRAME_LEN) {
        return 0;
    }
    const uint8_t *c = m->buf + MOTION_FRAME_LEN - 4;
    uint32_t crc = (uint32_t)c[0] | ((uint32_t)c[1] << 8) | ((uint32_t)c[2] << 16) | ((uint32_t)c[3] << 24);
    if (crc == ~m->crc) {
        uint8_t n = on_frame(m, now_ms, ack);
        m->len = 0;
        return n;
    }
    drop_start(m);
    return 0;
}

uint8_t motion_step_due(const motion_t *m, uint32_t now_ms) {
    if (m->state != BRIDGE_RUN) {
        return 0;
    }
    uint32_t since = now_ms - m->last_step_ms;
    return m->fresh || (m->pending && since >= MOTION_STEP_MIN_MS) || since >= MOTION_STEP_MAX_MS;
}

uint8_t motion_restart_next(const motion_t *m) { return m->fresh || m->state != BRIDGE_RUN; }

void motion_observation(const motion_t *m, float *obs) {
    uint8_t restart = motion_restart_next(m);
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) { /* counts times 1e-4 (a float divide costs 4 multiplies) */
        float now = (float)m->target[j] * 1e-4f;
        obs[DNN_CPG_JOINT_POS_AT + j] = now;
        obs[DNN_CPG_JOINT_DELTA_AT + j] = restart ? 0.0f : now - (float)m->prev_target[j] * 1e-4f;
    }
    motion_sensors(m, obs);
}

void motion_sensors(const motion_t *m, float *obs) {
    for (uint8_t k = 0; k < DNN_CPG_SENSOR_DIM; ++k) {
        obs[SENSOR_OBS_INDEX[k]] = m->sensors[k];
    }
}

#if DNN_CPG_STANCE
/* w_k = round((1 - s_k) 2^16) for k = 1 .. DNN_CPG_STANCE_STEPS (s_k the smoothstep of k / DNN_CPG_STANCE_STEPS) */
static const uint16_t STANCE_WEIGHT[DNN_CPG_STANCE_STEPS] PROGMEM = DNN_CPG_STANCE_WEIGHT_INIT;

/* |v| < limit for a finite v and a limit > 0, as the magnitude's bits (IEEE order; a float compare costs more) */
static uint8_t below(float v, float limit) {
    union {
        float f;
        uint32_t u;
    } a = {v}, b = {limit};
    return (a.u & 0x7FFFFFFFUL) < b.u;
}

/* The stance gate (motion_core.h): the blend stepped on the command, the targets blended into the pose (0). */
static void stance_gate(motion_t *m, int16_t target[BRIDGE_N_JOINTS]) {
    uint8_t up = below(m->command[DNN_CPG_STANCE_V_AT], DNN_CPG_STANCE_SPEED) &&
                 below(m->command[DNN_CPG_STANCE_W_AT], DNN_CPG_STANCE_YAW_RATE);
    if (m->fresh) {
        m->stance = up ? DNN_CPG_STANCE_STEPS : 0;
    } else if (up) {
        if (m->stance < DNN_CPG_STANCE_STEPS) {
            m->stance++;
        }
    } else if (m->stance > 0) {
        m->stance--;
    }
    if (m->stance == 0) { /* the network's targets as they are */
        return;
    }
    int32_t w = (int32_t)(uint16_t)DNN_PGM_I16(STANCE_WEIGHT + m->stance - 1);
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) {
        target[j] = (int16_t)(((int32_t)target[j] * w + 32768L) >> 16); /* |a| w + 2^15 < 2^31 */
    }
}
#endif

uint8_t motion_apply(motion_t *m, const int16_t policy_target[BRIDGE_N_JOINTS], uint32_t now_ms) {
    uint8_t mask = 0;
    int16_t target[BRIDGE_N_JOINTS];
    memcpy(target, policy_target, sizeof(target));
#if DNN_CPG_STANCE
    stance_gate(m, target);
#endif
    memcpy(m->prev_target, m->target, sizeof(m->target));
    for (uint8_t j = 0; j < BRIDGE_N_JOINTS; ++j) {
        int16_t a = target[j];
        if (a < m->lo[j]) {
            a = m->lo[j];
            mask |= (uint8_t)(1u << j);
        } else if (a > m->hi[j]) {
            a = m->hi[j];
            mask |= (uint8_t)(1u << j);
        }
        m->target[j] = a;
    }
    m->last_step_ms = now_ms;
    m->fresh = 0;
    m->pending = 0;
    m->steps++;
    return mask;
}
