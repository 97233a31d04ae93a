/* The C codec against the specification's test vectors: every valid vector's message encodes
 * to its hex and its hex decodes back to the message; every invalid vector is rejected with
 * its field. Built with -Wall -Wextra -Werror -std=c99 and ASan/UBSan by the Makefile. */
#include <stdio.h>
#include <string.h>

#include "vectors.h"
#include "zl_text.h"

#define N(a) (sizeof(a) / sizeof((a)[0]))

int main(void)
{
    unsigned i, failures = 0;
    uint8_t buf[ZL_MAX_MESSAGE], raw[256];
    char hex[2 * 256 + 1], text[1024], field[40];
    zl_message_t m, back;
    zl_error_t err;
    for (i = 0; i < N(VALID); i++) {
        int16_t n;
        int len;
        if (zl_text_parse(VALID[i].text, &m) != 0) {
            printf("FAIL %s: vector text unparsable\n", VALID[i].name);
            failures++;
            continue;
        }
        n = zl_encode(&m, buf, sizeof buf);
        if (n < 0) {
            printf("FAIL %s: encode returned %d\n", VALID[i].name, n);
            failures++;
            continue;
        }
        zl_hex_encode(buf, (size_t)n, hex);
        if (strcmp(hex, VALID[i].hex) != 0) {
            printf("FAIL %s: encoded %s, want %s\n", VALID[i].name, hex, VALID[i].hex);
            failures++;
        }
        len = zl_hex_decode(VALID[i].hex, raw, sizeof raw);
        if (zl_decode(raw, (uint16_t)len, &back, &err) != m.type) {
            zl_error_field(&err, field, sizeof field);
            printf("FAIL %s: decode rejected it (%s)\n", VALID[i].name, field);
            failures++;
            continue;
        }
        zl_text_format(&back, text, sizeof text);
        if (strcmp(text, VALID[i].text) != 0) {
            printf("FAIL %s: decoded '%s', want '%s'\n", VALID[i].name, text, VALID[i].text);
            failures++;
        }
    }
    for (i = 0; i < N(INVALID); i++) {
        int len = zl_hex_decode(INVALID[i].hex, raw, sizeof raw);
        if (len < 0 || zl_decode(raw, (uint16_t)len, &m, &err) >= 0) {
            printf("FAIL %s: accepted\n", INVALID[i].name);
            failures++;
            continue;
        }
        zl_error_field(&err, field, sizeof field);
        if (strcmp(field, INVALID[i].field) != 0) {
            printf("FAIL %s: field %s, want %s\n", INVALID[i].name, field, INVALID[i].field);
            failures++;
        }
    }
    /* The encoder refuses what the gateway rejects, and a short buffer. */
    memset(&m, 0, sizeof m);
    m.type = ZL_STATUS;
    m.u.h.robot_id = 0;
    if (zl_encode(&m, buf, sizeof buf) != ZL_E_ROBOT_ID) {
        printf("FAIL encoder accepted robot id 0\n");
        failures++;
    }
    m.u.h.robot_id = 7;
    if (zl_encode(&m, buf, 16) != ZL_E_BUFFER || zl_encode(&m, buf, 17) != ZL_STATUS_SIZE) {
        printf("FAIL encoder buffer bound\n");
        failures++;
    }
    printf("%u passed, %u failed\n", (unsigned)(N(VALID) + N(INVALID) + 2) - failures, failures);
    return failures ? 1 : 0;
}
