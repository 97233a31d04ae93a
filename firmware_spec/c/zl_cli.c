/* The C codec behind a line protocol, for the randomized cross-check with the Python codec:
 *   "E <text message>"  ->  "<hex>"  or  "ERR <field>"
 *   "D <hex>"           ->  "OK <text message>"  or  "ERR <field>"
 * one reply line per request line, until end of input. */
#include <stdio.h>
#include <string.h>

#include "zl_text.h"

int main(void)
{
    static char line[4096];
    static char out[4096];
    uint8_t buf[512];
    zl_message_t m;
    zl_error_t err;
    char field[40];
    while (fgets(line, sizeof line, stdin)) {
        if (line[0] == 'E') {
            int16_t n;
            if (zl_text_parse(line + 1, &m) != 0) {
                puts("ERR malformed");
                continue;
            }
            n = zl_encode(&m, buf, (uint8_t)ZL_MAX_MESSAGE);
            if (n < 0) {
                err.code = (int8_t)n;
                err.type = m.type;
                err.index = 0;
                zl_error_field(&err, field, sizeof field);
                printf("ERR %s\n", field);
            } else {
                zl_hex_encode(buf, (size_t)n, out);
                puts(out);
            }
        } else if (line[0] == 'D') {
            int n = zl_hex_decode(line + 2, buf, sizeof buf);
            if (n < 0) {
                puts("ERR malformed");
                continue;
            }
            if (zl_decode(buf, (uint16_t)n, &m, &err) < 0) {
                zl_error_field(&err, field, sizeof field);
                printf("ERR %s\n", field);
            } else {
                zl_text_format(&m, out, sizeof out);
                printf("OK %s\n", out);
            }
        } else {
            puts("ERR malformed");
        }
        fflush(stdout);
    }
    return 0;
}
