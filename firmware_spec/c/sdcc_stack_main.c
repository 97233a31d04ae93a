/* Stack use of the codec on the 8051, measured in the simulator (ucsim s51): the internal RAM
 * above the stack pointer is painted, the worst-case messages are encoded and decoded, and the
 * highest byte written is the stack's high-water mark. Results in XDATA (see the Makefile). */
#include "zigloc_msg.h"

__sfr __at(0x81) SP;
__xdata uint8_t stack_base, stack_peak, result_ok;
static uint8_t buf[ZL_MAX_MESSAGE];
static zl_message_t msg, back;

void measured(void) /* the simulator stops here */
{
}

void main(void)
{
    __idata uint8_t *p;
    uint8_t i, ok = 1;
    stack_base = SP;
    for (p = (__idata uint8_t *)(SP + 1); p != 0; p++) {
        *p = 0x5A; /* up to 0xFF; the pointer wraps to 0 */
    }
    msg.type = ZL_OBSERVATIONS;
    msg.u.h.robot_id = 9;
    msg.u.observations.count = ZL_MAX_ITEMS;
    for (i = 0; i < ZL_MAX_ITEMS; i++) {
        msg.u.observations.item[i].range_mm = 1000;
        msg.u.observations.item[i].bearing_mrad = -3142;
    }
    ok &= zl_encode(&msg, buf, sizeof buf) == 76;
    ok &= zl_decode(buf, 76, &back, 0) == ZL_OBSERVATIONS;
    msg.type = ZL_RANGES; /* set every ranges field: the union holds observation bytes */
    msg.u.ranges.count = ZL_MAX_ITEMS;
    msg.u.ranges.quality_kind = ZL_QUALITY_RSSI;
    for (i = 0; i < ZL_MAX_ITEMS; i++) {
        msg.u.ranges.item[i].subject_id = i;
        msg.u.ranges.item[i].kind = ZL_LANDMARK;
        msg.u.ranges.item[i].range_mm = 1000;
        msg.u.ranges.item[i].quality = -7300;
    }
    ok &= zl_encode(&msg, buf, sizeof buf) == 77;
    ok &= zl_decode(buf, 77, &back, 0) == ZL_RANGES;
    msg.type = ZL_ODOMETRY;
    msg.u.odometry.count = ZL_MAX_ITEMS;
    ok &= zl_encode(&msg, buf, sizeof buf) == 76;
    ok &= zl_decode(buf, 76, &back, 0) == ZL_ODOMETRY;
    msg.type = ZL_HELLO; /* the union still holds odometry bytes: set every hello field */
    msg.u.hello.fw_version = 0x0100;
    msg.u.hello.max_range_mm = 6000;
    msg.u.hello.fov_mrad = 1047;
    msg.u.hello.odom_rate_hz = 67;
    msg.u.hello.flags = 0;
    msg.u.hello.start_x_mm = ZL_INVALID_I32;
    msg.u.hello.start_y_mm = ZL_INVALID_I32;
    msg.u.hello.start_yaw_mrad = ZL_INVALID_I16;
    ok &= zl_encode(&msg, buf, sizeof buf) == ZL_HELLO_SIZE;
    ok &= zl_decode(buf, ZL_HELLO_SIZE, &back, 0) == ZL_HELLO;
    msg.type = ZL_STATUS;
    ok &= zl_encode(&msg, buf, sizeof buf) == ZL_STATUS_SIZE;
    ok &= zl_decode(buf, ZL_STATUS_SIZE, &back, 0) == ZL_STATUS;
    for (p = (__idata uint8_t *)0xFF; *p == 0x5A; p--) {
    }
    stack_peak = (uint8_t)(uint16_t)p;
    result_ok = ok ? 0xA5 : 0x00;
    measured();
    for (;;) {
    }
}
