/* zigloc robot messages, spec version 1: encoders and validating decoder (see zigloc_msg.h). */
#include "zigloc_msg.h"

/* --- little-endian byte access (no host endianness, no struct packing) ------------------- */
static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static uint16_t get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | ((uint16_t)p[1] << 8));
}

static int16_t get_i16(const uint8_t *p)
{
    uint16_t u = get_u16(p);
    /* two's complement without implementation-defined conversion */
    return (u & 0x8000u) ? (int16_t)(-(int16_t)(0x7FFFu - (u & 0x7FFFu)) - 1) : (int16_t)u;
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static int32_t get_i32(const uint8_t *p)
{
    uint32_t u = get_u32(p);
    return (u & 0x80000000UL) ? (int32_t)(-(int32_t)(0x7FFFFFFFUL - (u & 0x7FFFFFFFUL)) - 1)
                              : (int32_t)u;
}

static int16_t put_header(const zl_header_t *h, uint8_t type, uint8_t *buf, uint8_t cap,
                          uint8_t size)
{
    if (h->robot_id == 0u || h->robot_id == 255u) {
        return ZL_E_ROBOT_ID;
    }
    if (size > ZL_MAX_MESSAGE) {
        return ZL_E_LENGTH;
    }
    if (cap < size) {
        return ZL_E_BUFFER;
    }
    buf[0] = ZL_SPEC_VERSION;
    buf[1] = type;
    buf[2] = h->robot_id;
    put_u16(buf + 3, h->seq);
    put_u32(buf + 5, h->t_ms);
    return (int16_t)size;
}

/* --- field rules shared by the encoders and the decoder ---------------------------------- */
static int16_t check_hello(const zl_hello_t *m)
{
    uint8_t unknown = (uint8_t)((m->start_x_mm == ZL_INVALID_I32) +
                                (m->start_y_mm == ZL_INVALID_I32) +
                                (m->start_yaw_mrad == ZL_INVALID_I16));
    if (m->max_range_mm == ZL_INVALID_RANGE_MM) {
        return ZL_E_MAX_RANGE;
    }
    if (m->fov_mrad > ZL_MAX_FOV_MRAD) {
        return ZL_E_FOV;
    }
    if (unknown != 0u && unknown != 3u) {
        return ZL_E_START_POSE;
    }
    if (unknown == 0u &&
        (m->start_yaw_mrad > ZL_MAX_BEARING_MRAD || m->start_yaw_mrad < -ZL_MAX_BEARING_MRAD)) {
        return ZL_E_START_YAW;
    }
    return 0;
}

static int16_t check_sample(const zl_odom_sample_t *s, uint16_t last_offset, uint8_t first)
{
    if (s->v_mm_s == ZL_INVALID_I16) {
        return ZL_E_V;
    }
    if (s->w_mrad_s == ZL_INVALID_I16) {
        return ZL_E_W;
    }
    if (!first && s->offset_ms < last_offset) {
        return ZL_E_OFFSET;
    }
    return 0;
}

static int16_t check_item(const zl_obs_item_t *o)
{
    if (o->kind > ZL_ROBOT) {
        return ZL_E_KIND;
    }
    if (o->range_mm == ZL_INVALID_RANGE_MM) {
        return ZL_E_RANGE;
    }
    if (o->bearing_mrad == ZL_INVALID_I16) {
        return ZL_E_BEARING;
    }
    if (o->bearing_mrad > ZL_MAX_BEARING_MRAD || o->bearing_mrad < -ZL_MAX_BEARING_MRAD) {
        return ZL_E_BEARING;
    }
    return 0;
}

static int16_t check_range_item(const zl_range_item_t *o, uint8_t quality_kind)
{
    if (o->kind > ZL_ROBOT) {
        return ZL_E_KIND;
    }
    if (o->range_mm == ZL_INVALID_RANGE_MM) {
        return ZL_E_RANGE;
    }
    switch (quality_kind) {
    case ZL_QUALITY_SIGMA:
        return o->quality < 1 ? ZL_E_QUALITY : 0; /* int16_t: <= 32767 by type */
    case ZL_QUALITY_RSSI:
        return (o->quality < ZL_MIN_RSSI_CDBM || o->quality > ZL_MAX_RSSI_CDBM) ? ZL_E_QUALITY
                                                                                 : 0;
    default: /* ZL_QUALITY_NONE (the kind is checked before the items) */
        return o->quality != 0 ? ZL_E_QUALITY : 0;
    }
}

/* --- encoders ---------------------------------------------------------------------------- */
int16_t zl_encode_hello(const zl_hello_t *m, uint8_t *buf, uint8_t cap)
{
    int16_t r = check_hello(m);
    if (r < 0) {
        return r;
    }
    r = put_header(&m->h, ZL_HELLO, buf, cap, ZL_HELLO_SIZE);
    if (r < 0) {
        return r;
    }
    put_u16(buf + 9, m->fw_version);
    put_u16(buf + 11, m->max_range_mm);
    put_u16(buf + 13, m->fov_mrad);
    buf[15] = m->odom_rate_hz;
    buf[16] = m->flags;
    put_u32(buf + 17, (uint32_t)m->start_x_mm);
    put_u32(buf + 21, (uint32_t)m->start_y_mm);
    put_u16(buf + 25, (uint16_t)m->start_yaw_mrad);
    return r;
}

int16_t zl_encode_odometry(const zl_odometry_t *m, uint8_t *buf, uint8_t cap)
{
    uint8_t i;
    int16_t r;
    uint8_t *p;
    if (m->count == 0u || m->count > ZL_MAX_ITEMS) {
        return ZL_E_COUNT;
    }
    for (i = 0; i < m->count; i++) {
        r = check_sample(&m->s[i], i ? m->s[i - 1].offset_ms : 0u, (uint8_t)(i == 0u));
        if (r < 0) {
            return r;
        }
    }
    r = put_header(&m->h, ZL_ODOMETRY, buf, cap,
                   (uint8_t)(ZL_HEADER_SIZE + 1u + ZL_ITEM_SIZE * m->count));
    if (r < 0) {
        return r;
    }
    buf[9] = m->count;
    p = buf + 10;
    for (i = 0; i < m->count; i++, p += ZL_ITEM_SIZE) {
        put_u16(p, m->s[i].offset_ms);
        put_u16(p + 2, (uint16_t)m->s[i].v_mm_s);
        put_u16(p + 4, (uint16_t)m->s[i].w_mrad_s);
    }
    return r;
}

int16_t zl_encode_observations(const zl_observations_t *m, uint8_t *buf, uint8_t cap)
{
    uint8_t i;
    int16_t r;
    uint8_t *p;
    if (m->count == 0u || m->count > ZL_MAX_ITEMS) {
        return ZL_E_COUNT;
    }
    for (i = 0; i < m->count; i++) {
        r = check_item(&m->item[i]);
        if (r < 0) {
            return r;
        }
    }
    r = put_header(&m->h, ZL_OBSERVATIONS, buf, cap,
                   (uint8_t)(ZL_HEADER_SIZE + 1u + ZL_ITEM_SIZE * m->count));
    if (r < 0) {
        return r;
    }
    buf[9] = m->count;
    p = buf + 10;
    for (i = 0; i < m->count; i++, p += ZL_ITEM_SIZE) {
        p[0] = m->item[i].subject_id;
        p[1] = m->item[i].kind;
        put_u16(p + 2, m->item[i].range_mm);
        put_u16(p + 4, (uint16_t)m->item[i].bearing_mrad);
    }
    return r;
}

int16_t zl_encode_ranges(const zl_ranges_t *m, uint8_t *buf, uint8_t cap) ZL_REENTRANT
{
    uint8_t i;
    int16_t r;
    uint8_t *p;
    if (m->count == 0u || m->count > ZL_MAX_ITEMS) {
        return ZL_E_COUNT;
    }
    if (m->quality_kind > ZL_QUALITY_RSSI) {
        return ZL_E_QUALITY_KIND;
    }
    for (i = 0; i < m->count; i++) {
        r = check_range_item(&m->item[i], m->quality_kind);
        if (r < 0) {
            return r;
        }
    }
    r = put_header(&m->h, ZL_RANGES, buf, cap,
                   (uint8_t)(ZL_HEADER_SIZE + 2u + ZL_ITEM_SIZE * m->count));
    if (r < 0) {
        return r;
    }
    buf[9] = m->count;
    buf[10] = m->quality_kind;
    p = buf + 11;
    for (i = 0; i < m->count; i++, p += ZL_ITEM_SIZE) {
        p[0] = m->item[i].subject_id;
        p[1] = m->item[i].kind;
        put_u16(p + 2, m->item[i].range_mm);
        put_u16(p + 4, (uint16_t)m->item[i].quality);
    }
    return r;
}

int16_t zl_encode_status(const zl_status_t *m, uint8_t *buf, uint8_t cap)
{
    int16_t r = put_header(&m->h, ZL_STATUS, buf, cap, ZL_STATUS_SIZE);
    if (r < 0) {
        return r;
    }
    put_u16(buf + 9, m->battery_mv);
    put_u16(buf + 11, m->error_flags);
    put_u16(buf + 13, m->odom_dropped);
    put_u16(buf + 15, m->tx_retries);
    return r;
}

int16_t zl_encode(const zl_message_t *m, uint8_t *buf, uint8_t cap)
{
    switch (m->type) {
    case ZL_HELLO:
        return zl_encode_hello(&m->u.hello, buf, cap);
    case ZL_ODOMETRY:
        return zl_encode_odometry(&m->u.odometry, buf, cap);
    case ZL_OBSERVATIONS:
        return zl_encode_observations(&m->u.observations, buf, cap);
    case ZL_STATUS:
        return zl_encode_status(&m->u.status, buf, cap);
    case ZL_RANGES:
        return zl_encode_ranges(&m->u.ranges, buf, cap);
    default:
        return ZL_E_MSG_TYPE;
    }
}

/* --- decoder ----------------------------------------------------------------------------- */
static int16_t fail(zl_error_t *err, int16_t code, uint8_t index)
{
    if (err) {
        err->code = (int8_t)code;
        err->index = index;
    }
    return code;
}

/* The body of a counted message: count 1..11, head - 1 more bytes, then exactly count items. */
static int16_t check_count(const uint8_t *body, uint16_t blen, uint8_t head, zl_error_t *err)
{
    if (blen < 1u || body[0] == 0u || body[0] > ZL_MAX_ITEMS) {
        return fail(err, ZL_E_COUNT, 0);
    }
    if (blen < head || blen - head != (uint16_t)(ZL_ITEM_SIZE * body[0])) {
        return fail(err, ZL_E_BODY, 0);
    }
    return 0;
}

int16_t zl_decode(const uint8_t *buf, uint16_t len, zl_message_t *out, zl_error_t *err)
{
    const uint8_t *body = buf + ZL_HEADER_SIZE;
    uint16_t blen;
    uint8_t i;
    int16_t r;
    if (err) {
        err->code = 0;
        err->type = 0;
        err->index = 0;
    }
    if (len > ZL_MAX_MESSAGE) {
        return fail(err, ZL_E_LENGTH, 0);
    }
    if (len < ZL_HEADER_SIZE) {
        return fail(err, ZL_E_HEADER, 0);
    }
    if (buf[0] != ZL_SPEC_VERSION) {
        return fail(err, ZL_E_SPEC_VERSION, 0);
    }
    if (buf[2] == 0u || buf[2] == 255u) {
        return fail(err, ZL_E_ROBOT_ID, 0);
    }
    if (buf[1] < ZL_HELLO || buf[1] > ZL_RANGES) {
        return fail(err, ZL_E_MSG_TYPE, 0);
    }
    if (err) {
        err->type = buf[1];
    }
    out->type = buf[1];
    out->u.h.robot_id = buf[2];
    out->u.h.seq = get_u16(buf + 3);
    out->u.h.t_ms = get_u32(buf + 5);
    blen = (uint16_t)(len - ZL_HEADER_SIZE);
    switch (buf[1]) {
    case ZL_HELLO: {
        zl_hello_t *m = &out->u.hello;
        if (blen != ZL_HELLO_SIZE - ZL_HEADER_SIZE) {
            return fail(err, ZL_E_BODY, 0);
        }
        m->fw_version = get_u16(body);
        m->max_range_mm = get_u16(body + 2);
        m->fov_mrad = get_u16(body + 4);
        m->odom_rate_hz = body[6];
        m->flags = body[7];
        m->start_x_mm = get_i32(body + 8);
        m->start_y_mm = get_i32(body + 12);
        m->start_yaw_mrad = get_i16(body + 16);
        r = check_hello(m);
        return r < 0 ? fail(err, r, 0) : ZL_HELLO;
    }
    case ZL_ODOMETRY: {
        zl_odometry_t *m = &out->u.odometry;
        r = check_count(body, blen, 1u, err);
        if (r < 0) {
            return r;
        }
        m->count = body[0];
        for (i = 0; i < m->count; i++) {
            const uint8_t *p = body + 1 + ZL_ITEM_SIZE * i;
            m->s[i].offset_ms = get_u16(p);
            m->s[i].v_mm_s = get_i16(p + 2);
            m->s[i].w_mrad_s = get_i16(p + 4);
            r = check_sample(&m->s[i], i ? m->s[i - 1].offset_ms : 0u, (uint8_t)(i == 0u));
            if (r < 0) {
                return fail(err, r, i);
            }
        }
        return ZL_ODOMETRY;
    }
    case ZL_OBSERVATIONS: {
        zl_observations_t *m = &out->u.observations;
        r = check_count(body, blen, 1u, err);
        if (r < 0) {
            return r;
        }
        m->count = body[0];
        for (i = 0; i < m->count; i++) {
            const uint8_t *p = body + 1 + ZL_ITEM_SIZE * i;
            m->item[i].subject_id = p[0];
            m->item[i].kind = p[1];
            m->item[i].range_mm = get_u16(p + 2);
            m->item[i].bearing_mrad = get_i16(p + 4);
            r = check_item(&m->item[i]);
            if (r < 0) {
                return fail(err, r, i);
            }
        }
        return ZL_OBSERVATIONS;
    }
    case ZL_RANGES: {
        zl_ranges_t *m = &out->u.ranges;
        r = check_count(body, blen, 2u, err);
        if (r < 0) {
            return r;
        }
        m->count = body[0];
        m->quality_kind = body[1];
        if (m->quality_kind > ZL_QUALITY_RSSI) {
            return fail(err, ZL_E_QUALITY_KIND, 0);
        }
        for (i = 0; i < m->count; i++) {
            const uint8_t *p = body + 2 + ZL_ITEM_SIZE * i;
            m->item[i].subject_id = p[0];
            m->item[i].kind = p[1];
            m->item[i].range_mm = get_u16(p + 2);
            m->item[i].quality = get_i16(p + 4);
            r = check_range_item(&m->item[i], m->quality_kind);
            if (r < 0) {
                return fail(err, r, i);
            }
        }
        return ZL_RANGES;
    }
    default: { /* ZL_STATUS */
        zl_status_t *m = &out->u.status;
        if (blen != ZL_STATUS_SIZE - ZL_HEADER_SIZE) {
            return fail(err, ZL_E_BODY, 0);
        }
        m->battery_mv = get_u16(body);
        m->error_flags = get_u16(body + 2);
        m->odom_dropped = get_u16(body + 4);
        m->tx_retries = get_u16(body + 6);
        return ZL_STATUS;
    }
    }
}
