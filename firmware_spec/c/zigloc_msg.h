/* zigloc robot messages, spec version 1 (firmware_spec/SPEC.md): encoders and a validating
 * decoder for robot firmware. C99, no dynamic memory, no floating point, no dependence on the
 * host's endianness or struct packing (every byte is written and read explicitly, little-endian).
 * Builds with gcc and with SDCC for the CC2530's 8051 core (-mmcs51 --model-large).
 *
 * Units are the wire's: mm, mrad, ms, mm/s, mrad/s (SPEC.md section 3). Every function returns
 * a length (>= 0) or a negative ZL_E_* code; the codes name the rule of SPEC.md section 5 that
 * failed, in the order the gateway checks them, so firmware that self-tests with zl_decode()
 * rejects exactly what the gateway would. */
#ifndef ZIGLOC_MSG_H
#define ZIGLOC_MSG_H

#include <stdint.h>

/* SDCC: the functions added after the first release keep their locals and spills on the
 * stack, not in the 8051's scarce directly addressed RAM (DSEG), which firmware needs. */
#ifdef __SDCC
#define ZL_REENTRANT __reentrant
#else
#define ZL_REENTRANT
#endif

#define ZL_SPEC_VERSION 1u
#define ZL_ENDPOINT 0x0Au
#define ZL_PROFILE_ID 0xC25Du
#define ZL_CLUSTER_ID 0xFC10u
#define ZL_DEVICE_ID 0x0001u
#define ZL_MAX_MESSAGE 80u   /* one unfragmented APS frame with security on */
#define ZL_HEADER_SIZE 9u
#define ZL_HELLO_SIZE 27u
#define ZL_STATUS_SIZE 17u
#define ZL_ITEM_SIZE 6u      /* one odometry sample or one observation */
#define ZL_MAX_ITEMS 11u     /* (80 - 9 - 1) / 6; ranges: (80 - 9 - 2) / 6 is 11 too */
#define ZL_INVALID_I16 (-32767 - 1)
#define ZL_INVALID_I32 (-2147483647L - 1)
#define ZL_INVALID_RANGE_MM 0xFFFFu
#define ZL_MAX_BEARING_MRAD 3142
#define ZL_MAX_FOV_MRAD 6283u
#define ZL_MAX_SIGMA_MM 32767    /* a range sigma is 1..32767 mm */
#define ZL_MIN_RSSI_CDBM (-15000) /* RSSI -150.00 .. +30.00 dBm, in 0.01 dBm */
#define ZL_MAX_RSSI_CDBM 3000

enum zl_msg_type {
    ZL_HELLO = 1,
    ZL_ODOMETRY = 2,
    ZL_OBSERVATIONS = 3,
    ZL_STATUS = 4,
    ZL_RANGES = 5            /* range-only readings (UWB two-way ranging, RSSI) */
};
enum zl_subject_kind { ZL_LANDMARK = 0, ZL_ROBOT = 1 };
/* What the items' quality field of a ranges message holds (one kind per message). */
enum zl_range_quality {
    ZL_QUALITY_NONE = 0,     /* nothing (0): the gateway's configured range noise applies */
    ZL_QUALITY_SIGMA = 1,    /* the range's standard deviation, mm, 1..32767 */
    ZL_QUALITY_RSSI = 2      /* the RSSI the range was derived from, 0.01 dBm, -15000..3000 */
};

/* Errors, in the order SPEC.md section 5 checks them. The field names of vectors/invalid.json
 * are given by zl_error_field(). */
enum zl_error {
    ZL_E_LENGTH = -1,        /* longer than 80 bytes: "length" */
    ZL_E_HEADER = -2,        /* shorter than the header: "header" */
    ZL_E_SPEC_VERSION = -3,  /* "spec_version" */
    ZL_E_ROBOT_ID = -4,      /* 0 or 255: "robot_id" */
    ZL_E_MSG_TYPE = -5,      /* "msg_type" */
    ZL_E_BODY = -6,          /* short or trailing bytes: "hello", "status", "items", "samples" */
    ZL_E_COUNT = -7,         /* 0 or above 11: "items.count", "samples.count" */
    ZL_E_MAX_RANGE = -8,     /* "max_range_mm" */
    ZL_E_FOV = -9,           /* "fov_mrad" */
    ZL_E_START_POSE = -10,   /* partly unknown: "start_pose" */
    ZL_E_START_YAW = -11,    /* "start_yaw_mrad" */
    ZL_E_V = -12,            /* "samples[i].v" */
    ZL_E_W = -13,            /* "samples[i].w" */
    ZL_E_OFFSET = -14,       /* "samples[i].offset_ms" */
    ZL_E_KIND = -15,         /* "items[i].kind" */
    ZL_E_RANGE = -16,        /* "items[i].range_mm" */
    ZL_E_BEARING = -17,      /* "items[i].bearing_mrad" */
    ZL_E_BUFFER = -18,       /* encoder: the caller's buffer is too small (local error) */
    ZL_E_QUALITY_KIND = -19, /* ranges: unknown quality kind: "quality_kind" */
    ZL_E_QUALITY = -20       /* ranges: "items[i].quality" outside its kind's range */
};

typedef struct {
    uint8_t robot_id;        /* 1..254 */
    uint16_t seq;            /* +1 per message of any type, wraps */
    uint32_t t_ms;           /* robot clock, ms since boot, wraps */
} zl_header_t;

typedef struct {
    zl_header_t h;
    uint16_t fw_version;     /* major << 8 | minor */
    uint16_t max_range_mm;   /* 0..65534 */
    uint16_t fov_mrad;       /* 0..6283 */
    uint8_t odom_rate_hz;
    uint8_t flags;           /* bit 0: start pose surveyed */
    int32_t start_x_mm;      /* ZL_INVALID_I32: unknown (all three or none) */
    int32_t start_y_mm;
    int16_t start_yaw_mrad;  /* -3142..3142, ZL_INVALID_I16: unknown */
} zl_hello_t;

typedef struct {
    uint16_t offset_ms;      /* after the header time, non-decreasing */
    int16_t v_mm_s;          /* forward speed */
    int16_t w_mrad_s;        /* turn rate, CCW positive */
} zl_odom_sample_t;

typedef struct {
    zl_header_t h;
    uint8_t count;           /* 1..11 */
    zl_odom_sample_t s[ZL_MAX_ITEMS];
} zl_odometry_t;

typedef struct {
    uint8_t subject_id;      /* landmark or robot id */
    uint8_t kind;            /* enum zl_subject_kind */
    uint16_t range_mm;       /* 0..65534 */
    int16_t bearing_mrad;    /* -3142..3142, body frame, CCW positive */
} zl_obs_item_t;

typedef struct {
    zl_header_t h;
    uint8_t count;           /* 1..11 */
    zl_obs_item_t item[ZL_MAX_ITEMS];
} zl_observations_t;

typedef struct {
    uint8_t subject_id;      /* anchor (landmark) or robot id */
    uint8_t kind;            /* enum zl_subject_kind */
    uint16_t range_mm;       /* 0..65534 */
    int16_t quality;         /* as the message's quality_kind says */
} zl_range_item_t;

typedef struct {
    zl_header_t h;
    uint8_t count;           /* 1..11 */
    uint8_t quality_kind;    /* enum zl_range_quality */
    zl_range_item_t item[ZL_MAX_ITEMS];
} zl_ranges_t;

typedef struct {
    zl_header_t h;
    uint16_t battery_mv;
    uint16_t error_flags;
    uint16_t odom_dropped;
    uint16_t tx_retries;
} zl_status_t;

typedef struct {
    uint8_t type;            /* enum zl_msg_type */
    union {
        zl_header_t h;       /* every member starts with the header */
        zl_hello_t hello;
        zl_odometry_t odometry;
        zl_observations_t observations;
        zl_status_t status;
        zl_ranges_t ranges;
    } u;
} zl_message_t;

/* Where a decode failed: the code and, for item errors, the item's index. */
typedef struct {
    int8_t code;             /* enum zl_error, 0 when none */
    uint8_t type;            /* the message type, when known (to name body errors) */
    uint8_t index;           /* item or sample index for ZL_E_V ... ZL_E_BEARING, ZL_E_QUALITY */
} zl_error_t;

/* Encoders: write the message into buf (cap bytes); return its length or a negative code.
 * They refuse what the gateway would reject (the same ZL_E_* codes). */
int16_t zl_encode_hello(const zl_hello_t *m, uint8_t *buf, uint8_t cap);
int16_t zl_encode_odometry(const zl_odometry_t *m, uint8_t *buf, uint8_t cap);
int16_t zl_encode_observations(const zl_observations_t *m, uint8_t *buf, uint8_t cap);
int16_t zl_encode_status(const zl_status_t *m, uint8_t *buf, uint8_t cap);
int16_t zl_encode_ranges(const zl_ranges_t *m, uint8_t *buf, uint8_t cap) ZL_REENTRANT;
int16_t zl_encode(const zl_message_t *m, uint8_t *buf, uint8_t cap);

/* Decoder and validator: fills out and returns the message type, or a negative code with
 * err (may be NULL) saying where. len is the AF payload length (any value; > 80 is refused). */
int16_t zl_decode(const uint8_t *buf, uint16_t len, zl_message_t *out, zl_error_t *err);

/* The field name of an error as SPEC.md and vectors/invalid.json spell it, e.g.
 * "items[2].bearing_mrad"; written into name (cap bytes, NUL-terminated). Host-side helper for
 * tests and logs; firmware need not link it. Returns the length written. */
uint8_t zl_error_field(const zl_error_t *err, char *name, uint8_t cap);

#endif /* ZIGLOC_MSG_H */
