/* zigloc robot messages, spec version 1 (see SPEC.md). Little-endian, packed, no padding.
 * A sketch for firmware authors: the byte layouts of SPEC.md section 3 as encode helpers.
 * Units on the wire: mm, mrad, ms, mm/s, mrad/s. */
#ifndef ZIGLOC_MSG_H
#define ZIGLOC_MSG_H

#include <stdint.h>
#include <stddef.h>

#define ZIGLOC_SPEC_VERSION 1u
#define ZIGLOC_ENDPOINT 0x0Au
#define ZIGLOC_PROFILE_ID 0xC25Du
#define ZIGLOC_CLUSTER_ID 0xFC10u
#define ZIGLOC_MAX_MESSAGE 80u
#define ZIGLOC_HEADER_SIZE 9u
#define ZIGLOC_MAX_ODOM_SAMPLES 11u
#define ZIGLOC_MAX_OBSERVATIONS 11u
#define ZIGLOC_INVALID_I16 ((int16_t)-32768)
#define ZIGLOC_INVALID_I32 ((int32_t)INT32_MIN)
#define ZIGLOC_INVALID_RANGE_MM 0xFFFFu

enum zigloc_msg_type {
    ZIGLOC_HELLO = 1,
    ZIGLOC_ODOMETRY = 2,
    ZIGLOC_OBSERVATIONS = 3,
    ZIGLOC_STATUS = 4
};

enum zigloc_subject_kind { ZIGLOC_LANDMARK = 0, ZIGLOC_ROBOT = 1 };

typedef struct {
    uint16_t offset_ms; /* after the header time */
    int16_t v_mm_s;
    int16_t w_mrad_s;
} zigloc_odom_sample;

typedef struct {
    uint8_t subject_id;
    uint8_t kind; /* enum zigloc_subject_kind */
    uint16_t range_mm;
    int16_t bearing_mrad; /* -3142..3142, body frame, CCW positive */
} zigloc_observation;

static inline size_t zigloc_put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
    return 2;
}

static inline size_t zigloc_put_u32(uint8_t *p, uint32_t v) {
    size_t i;
    for (i = 0; i < 4; i++) {
        p[i] = (uint8_t)((v >> (8u * i)) & 0xFFu);
    }
    return 4;
}

static inline size_t zigloc_put_header(uint8_t *p, uint8_t type, uint8_t robot_id,
                                       uint16_t seq, uint32_t t_ms) {
    p[0] = ZIGLOC_SPEC_VERSION;
    p[1] = type;
    p[2] = robot_id;
    zigloc_put_u16(p + 3, seq);
    zigloc_put_u32(p + 5, t_ms);
    return ZIGLOC_HEADER_SIZE;
}

/* Encode an observations message into buf (>= 80 bytes); returns its length or 0. */
static inline size_t zigloc_encode_observations(uint8_t *buf, uint8_t robot_id, uint16_t seq,
                                                uint32_t t_ms, const zigloc_observation *obs,
                                                uint8_t count) {
    size_t n, i;
    if (count == 0 || count > ZIGLOC_MAX_OBSERVATIONS) {
        return 0;
    }
    n = zigloc_put_header(buf, ZIGLOC_OBSERVATIONS, robot_id, seq, t_ms);
    buf[n++] = count;
    for (i = 0; i < count; i++) {
        buf[n++] = obs[i].subject_id;
        buf[n++] = obs[i].kind;
        n += zigloc_put_u16(buf + n, obs[i].range_mm);
        n += zigloc_put_u16(buf + n, (uint16_t)obs[i].bearing_mrad);
    }
    return n;
}

/* Encode an odometry message into buf (>= 80 bytes); returns its length or 0. */
static inline size_t zigloc_encode_odometry(uint8_t *buf, uint8_t robot_id, uint16_t seq,
                                            uint32_t t_ms, const zigloc_odom_sample *s,
                                            uint8_t count) {
    size_t n, i;
    if (count == 0 || count > ZIGLOC_MAX_ODOM_SAMPLES) {
        return 0;
    }
    n = zigloc_put_header(buf, ZIGLOC_ODOMETRY, robot_id, seq, t_ms);
    buf[n++] = count;
    for (i = 0; i < count; i++) {
        n += zigloc_put_u16(buf + n, s[i].offset_ms);
        n += zigloc_put_u16(buf + n, (uint16_t)s[i].v_mm_s);
        n += zigloc_put_u16(buf + n, (uint16_t)s[i].w_mrad_s);
    }
    return n;
}

#endif /* ZIGLOC_MSG_H */
