/* The 8051 image of the example node loop (SDCC, -mmcs51 --model-large), with a stand-in for
 * the radio: on a CC2530 zl_radio_send() is the integrator's AF_DataRequest wrapper. */
#include "example_node.h"

static volatile uint8_t __xdata radio_out[ZL_MAX_MESSAGE];
static zl_node_t node;
static zl_hello_t hello;
static zl_obs_item_t frame[ZL_MAX_ITEMS + 1];
static zl_range_item_t ranges[ZL_MAX_ITEMS + 1];

int8_t zl_radio_send(const uint8_t *payload, uint8_t len)
{
    uint8_t i;
    for (i = 0; i < len; i++) {
        radio_out[i] = payload[i];
    }
    return 0;
}

void main(void)
{
    uint32_t t = 0;
    zl_node_init(&node, 1);
    hello.start_x_mm = ZL_INVALID_I32;
    hello.start_y_mm = ZL_INVALID_I32;
    hello.start_yaw_mrad = ZL_INVALID_I16;
    zl_node_hello(&node, t, &hello);
    for (;;) {
        t += 15;
        zl_node_odometry(&node, t, 300, 0);
        zl_node_poll(&node, t);
        if ((t & 0x1FFu) == 0u) {
            zl_node_observations(&node, t, frame, ZL_MAX_ITEMS + 1);
            zl_node_ranges(&node, t, ZL_QUALITY_NONE, ranges, ZL_MAX_ITEMS + 1);
            zl_node_status(&node, t, 14400, 0);
        }
    }
}
