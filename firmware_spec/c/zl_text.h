/* Host-side text form of messages, for the tests and the cross-check CLI (not for firmware).
 * One line, wire units, space-separated:
 *   hello        1 robot seq t_ms fw max_range fov rate flags x y yaw
 *   odometry     2 robot seq t_ms n (offset v w) x n
 *   observations 3 robot seq t_ms n (subject kind range bearing) x n
 *   status       4 robot seq t_ms battery errors dropped retries
 *   ranges       5 robot seq t_ms n quality_kind (subject kind range quality) x n */
#ifndef ZL_TEXT_H
#define ZL_TEXT_H
#include <stddef.h>
#include "zigloc_msg.h"

int zl_text_parse(const char *line, zl_message_t *m);   /* 0 ok, -1 malformed */
void zl_text_format(const zl_message_t *m, char *out, size_t cap);
int zl_hex_decode(const char *hex, uint8_t *buf, size_t cap); /* bytes, or -1 */
void zl_hex_encode(const uint8_t *buf, size_t n, char *out);
#endif
