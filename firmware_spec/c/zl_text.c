/* Host-side text form of messages (see zl_text.h). */
#include "zl_text.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int next(const char **p, long long *v)
{
    char *end;
    while (**p == ' ') {
        (*p)++;
    }
    if (**p == '\0' || **p == '\n') {
        return -1;
    }
    *v = strtoll(*p, &end, 10);
    if (end == *p) {
        return -1;
    }
    *p = end;
    return 0;
}

int zl_text_parse(const char *line, zl_message_t *m)
{
    long long f[4 + 2 + 4 * ZL_MAX_ITEMS];
    const char *p = line;
    int n = 0;
    int i;
    memset(m, 0, sizeof *m);
    while (n < (int)(sizeof f / sizeof f[0]) && next(&p, &f[n]) == 0) {
        n++;
    }
    if (n < 4) {
        return -1;
    }
    m->type = (uint8_t)f[0];
    m->u.h.robot_id = (uint8_t)f[1];
    m->u.h.seq = (uint16_t)f[2];
    m->u.h.t_ms = (uint32_t)f[3];
    switch (m->type) {
    case ZL_HELLO:
        if (n != 12) {
            return -1;
        }
        m->u.hello.fw_version = (uint16_t)f[4];
        m->u.hello.max_range_mm = (uint16_t)f[5];
        m->u.hello.fov_mrad = (uint16_t)f[6];
        m->u.hello.odom_rate_hz = (uint8_t)f[7];
        m->u.hello.flags = (uint8_t)f[8];
        m->u.hello.start_x_mm = (int32_t)f[9];
        m->u.hello.start_y_mm = (int32_t)f[10];
        m->u.hello.start_yaw_mrad = (int16_t)f[11];
        return 0;
    case ZL_ODOMETRY:
    case ZL_OBSERVATIONS: {
        int per = m->type == ZL_ODOMETRY ? 3 : 4;
        int count = n > 4 ? (int)f[4] : -1;
        if (count < 0 || count > (int)ZL_MAX_ITEMS || n != 5 + per * count) {
            return -1;
        }
        for (i = 0; i < count; i++) {
            const long long *g = &f[5 + per * i];
            if (m->type == ZL_ODOMETRY) {
                m->u.odometry.s[i].offset_ms = (uint16_t)g[0];
                m->u.odometry.s[i].v_mm_s = (int16_t)g[1];
                m->u.odometry.s[i].w_mrad_s = (int16_t)g[2];
            } else {
                m->u.observations.item[i].subject_id = (uint8_t)g[0];
                m->u.observations.item[i].kind = (uint8_t)g[1];
                m->u.observations.item[i].range_mm = (uint16_t)g[2];
                m->u.observations.item[i].bearing_mrad = (int16_t)g[3];
            }
        }
        if (m->type == ZL_ODOMETRY) {
            m->u.odometry.count = (uint8_t)count;
        } else {
            m->u.observations.count = (uint8_t)count;
        }
        return 0;
    }
    case ZL_RANGES: {
        int count = n > 5 ? (int)f[4] : -1;
        if (count < 0 || count > (int)ZL_MAX_ITEMS || n != 6 + 4 * count) {
            return -1;
        }
        m->u.ranges.count = (uint8_t)count;
        m->u.ranges.quality_kind = (uint8_t)f[5];
        for (i = 0; i < count; i++) {
            const long long *g = &f[6 + 4 * i];
            m->u.ranges.item[i].subject_id = (uint8_t)g[0];
            m->u.ranges.item[i].kind = (uint8_t)g[1];
            m->u.ranges.item[i].range_mm = (uint16_t)g[2];
            m->u.ranges.item[i].quality = (int16_t)g[3];
        }
        return 0;
    }
    case ZL_STATUS:
        if (n != 8) {
            return -1;
        }
        m->u.status.battery_mv = (uint16_t)f[4];
        m->u.status.error_flags = (uint16_t)f[5];
        m->u.status.odom_dropped = (uint16_t)f[6];
        m->u.status.tx_retries = (uint16_t)f[7];
        return 0;
    default:
        return -1;
    }
}

void zl_text_format(const zl_message_t *m, char *out, size_t cap)
{
    size_t k;
    int i;
    k = (size_t)snprintf(out, cap, "%u %u %u %lu", m->type, m->u.h.robot_id, m->u.h.seq,
                         (unsigned long)m->u.h.t_ms);
    switch (m->type) {
    case ZL_HELLO: {
        const zl_hello_t *h = &m->u.hello;
        snprintf(out + k, cap - k, " %u %u %u %u %u %ld %ld %d", h->fw_version, h->max_range_mm,
                 h->fov_mrad, h->odom_rate_hz, h->flags, (long)h->start_x_mm,
                 (long)h->start_y_mm, h->start_yaw_mrad);
        break;
    }
    case ZL_ODOMETRY:
        k += (size_t)snprintf(out + k, cap - k, " %u", m->u.odometry.count);
        for (i = 0; i < m->u.odometry.count && k < cap; i++) {
            const zl_odom_sample_t *s = &m->u.odometry.s[i];
            k += (size_t)snprintf(out + k, cap - k, " %u %d %d", s->offset_ms, s->v_mm_s,
                                  s->w_mrad_s);
        }
        break;
    case ZL_OBSERVATIONS:
        k += (size_t)snprintf(out + k, cap - k, " %u", m->u.observations.count);
        for (i = 0; i < m->u.observations.count && k < cap; i++) {
            const zl_obs_item_t *o = &m->u.observations.item[i];
            k += (size_t)snprintf(out + k, cap - k, " %u %u %u %d", o->subject_id, o->kind,
                                  o->range_mm, o->bearing_mrad);
        }
        break;
    case ZL_RANGES:
        k += (size_t)snprintf(out + k, cap - k, " %u %u", m->u.ranges.count,
                              m->u.ranges.quality_kind);
        for (i = 0; i < m->u.ranges.count && k < cap; i++) {
            const zl_range_item_t *o = &m->u.ranges.item[i];
            k += (size_t)snprintf(out + k, cap - k, " %u %u %u %d", o->subject_id, o->kind,
                                  o->range_mm, o->quality);
        }
        break;
    default: {
        const zl_status_t *s = &m->u.status;
        snprintf(out + k, cap - k, " %u %u %u %u", s->battery_mv, s->error_flags,
                 s->odom_dropped, s->tx_retries);
        break;
    }
    }
}

int zl_hex_decode(const char *hex, uint8_t *buf, size_t cap)
{
    size_t n = strlen(hex);
    size_t i;
    while (n && (hex[n - 1] == '\n' || hex[n - 1] == ' ')) {
        n--;
    }
    if (n % 2 || n / 2 > cap) {
        return -1;
    }
    for (i = 0; i < n / 2; i++) {
        unsigned v;
        if (sscanf(hex + 2 * i, "%2x", &v) != 1) {
            return -1;
        }
        buf[i] = (uint8_t)v;
    }
    return (int)(n / 2);
}

void zl_hex_encode(const uint8_t *buf, size_t n, char *out)
{
    size_t i;
    for (i = 0; i < n; i++) {
        sprintf(out + 2 * i, "%02x", buf[i]);
    }
    out[2 * n] = '\0';
}
