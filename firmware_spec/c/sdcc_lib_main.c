/* The 8051 image of the codec alone (SDCC, -mmcs51 --model-large): every encoder and the
 * decoder linked and called, so their code and data size can be read from the .mem file. */
#include "zigloc_msg.h"

static uint8_t buf[ZL_MAX_MESSAGE];
static zl_message_t msg;
volatile int16_t zl_sink;

void main(void)
{
    msg.type = ZL_STATUS;
    msg.u.h.robot_id = 1;
    zl_sink = zl_encode(&msg, buf, sizeof buf);
    zl_sink += zl_encode_hello(&msg.u.hello, buf, sizeof buf);
    zl_sink += zl_encode_odometry(&msg.u.odometry, buf, sizeof buf);
    zl_sink += zl_encode_observations(&msg.u.observations, buf, sizeof buf);
    zl_sink += zl_encode_ranges(&msg.u.ranges, buf, sizeof buf);
    zl_sink += zl_decode(buf, ZL_STATUS_SIZE, &msg, 0);
    for (;;) {
    }
}
