/* An example robot-node message loop on the zigloc codec (informative; see example_node.c). */
#ifndef ZIGLOC_EXAMPLE_NODE_H
#define ZIGLOC_EXAMPLE_NODE_H
#include "zigloc_msg.h"

#define ZL_NODE_ODOM_SPAN_MS 150u
#define ZL_NODE_E_RADIO (-100)    /* zl_radio_send refused the message (counted, not fatal) */ /* SPEC.md 7: odometry leaves <= 150 ms after its first sample */

/* Supplied by the integrator: hand one AF payload to the radio (Z-Stack: AF_DataRequest). 0 ok. */
int8_t zl_radio_send(const uint8_t *payload, uint8_t len);

typedef struct {
    uint8_t robot_id;
    uint16_t seq;             /* next sequence number; wraps 65535 -> 0 */
    zl_odometry_t odo;        /* the batch being filled */
    uint16_t sent;            /* messages handed to the radio */
    uint16_t send_failures;   /* zl_radio_send refusals (reported as status tx_retries) */
    uint16_t odom_dropped;    /* samples lost to refusals (status odom_dropped) */
} zl_node_t;

void zl_node_init(zl_node_t *n, uint8_t robot_id);
int16_t zl_node_hello(zl_node_t *n, uint32_t now_ms, const zl_hello_t *info);
int16_t zl_node_odometry(zl_node_t *n, uint32_t now_ms, int16_t v_mm_s, int16_t w_mrad_s);
int16_t zl_node_poll(zl_node_t *n, uint32_t now_ms);
int16_t zl_node_observations(zl_node_t *n, uint32_t frame_ms, const zl_obs_item_t *items,
                             uint8_t count);
int16_t zl_node_ranges(zl_node_t *n, uint32_t frame_ms, uint8_t quality_kind,
                       const zl_range_item_t *items, uint8_t count) ZL_REENTRANT;
int16_t zl_node_status(zl_node_t *n, uint32_t now_ms, uint16_t battery_mv, uint16_t errors);
#endif
