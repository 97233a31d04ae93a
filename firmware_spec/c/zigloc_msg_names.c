/* zl_error_field(): the field names of SPEC.md section 5 (host tests and logs; firmware that
 * does not print errors need not link this file). */
#include "zigloc_msg.h"

/* --- error names ------------------------------------------------------------------------- */
static uint8_t append(char *dst, uint8_t at, uint8_t cap, const char *s)
{
    while (*s && at + 1u < cap) {
        dst[at++] = *s++;
    }
    if (cap) {
        dst[at] = '\0';
    }
    return at;
}

uint8_t zl_error_field(const zl_error_t *err, char *name, uint8_t cap)
{
    static const char *const plain[] = {"",         "length",   "header", "spec_version",
                                        "robot_id", "msg_type"};
    const char *body = err->type == ZL_HELLO    ? "hello"
                       : err->type == ZL_STATUS ? "status"
                       : err->type == ZL_ODOMETRY ? "samples"
                                                  : "items";
    const char *leaf = "";
    uint8_t n = 0;
    char idx[4];
    uint8_t k = 0;
    int16_t code = err->code;
    if (cap == 0u) {
        return 0;
    }
    name[0] = '\0';
    if (code >= ZL_E_MSG_TYPE && code <= ZL_E_LENGTH) {
        return append(name, 0, cap, plain[-code]);
    }
    switch (code) {
    case ZL_E_BODY:
        return append(name, 0, cap, body);
    case ZL_E_COUNT:
        n = append(name, 0, cap, body);
        return append(name, n, cap, ".count");
    case ZL_E_MAX_RANGE:
        return append(name, 0, cap, "max_range_mm");
    case ZL_E_FOV:
        return append(name, 0, cap, "fov_mrad");
    case ZL_E_START_POSE:
        return append(name, 0, cap, "start_pose");
    case ZL_E_START_YAW:
        return append(name, 0, cap, "start_yaw_mrad");
    case ZL_E_V:
        leaf = "].v";
        break;
    case ZL_E_W:
        leaf = "].w";
        break;
    case ZL_E_OFFSET:
        leaf = "].offset_ms";
        break;
    case ZL_E_KIND:
        leaf = "].kind";
        break;
    case ZL_E_RANGE:
        leaf = "].range_mm";
        break;
    case ZL_E_BEARING:
        leaf = "].bearing_mrad";
        break;
    case ZL_E_QUALITY_KIND:
        return append(name, 0, cap, "quality_kind");
    case ZL_E_QUALITY:
        leaf = "].quality";
        break;
    default:
        return append(name, 0, cap, "buffer");
    }
    n = append(name, 0, cap, body);
    n = append(name, n, cap, "[");
    if (err->index >= 10u) {
        idx[k++] = (char)('0' + err->index / 10u);
    }
    idx[k++] = (char)('0' + err->index % 10u);
    idx[k] = '\0';
    n = append(name, n, cap, idx);
    return append(name, n, cap, leaf);
}
