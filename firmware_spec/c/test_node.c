/* The example node loop on the host: 67 Hz odometry across the 2^32 ms clock wrap and the
 * 65535 -> 0 sequence wrap, 2.6 Hz sensor frames of up to 25 observations, 5 Hz UWB range
 * frames to up to 14 anchors and robots (sigma per range) and RSSI range frames. Every message
 * it sends must decode, odometry batches hold <= 11 samples spanning < 150 ms, frames split at
 * 11 items with the frame's time, and sequence numbers run +1 without a gap. */
#include <stdio.h>
#include <string.h>

#include "example_node.h"

static unsigned failures, messages, odo_msgs, obs_msgs, obs_items, range_msgs, range_items;
static uint16_t expect_seq;
static int seen_first;

#define CHECK(c, ...)                 \
    do {                              \
        if (!(c)) {                   \
            printf("FAIL: " __VA_ARGS__); \
            printf("\n");             \
            failures++;               \
        }                             \
    } while (0)

int8_t zl_radio_send(const uint8_t *payload, uint8_t len)
{
    zl_message_t m;
    zl_error_t err;
    int16_t t = zl_decode(payload, len, &m, &err);
    messages++;
    CHECK(t > 0, "message %u does not decode (%d)", messages, t);
    if (t <= 0) {
        return 0;
    }
    CHECK(!seen_first || m.u.h.seq == expect_seq, "seq %u, want %u", m.u.h.seq, expect_seq);
    seen_first = 1;
    expect_seq = (uint16_t)(m.u.h.seq + 1u);
    if (t == ZL_ODOMETRY) {
        uint8_t c = m.u.odometry.count;
        odo_msgs++;
        CHECK(c >= 1 && c <= 11, "odometry count %u", c);
        CHECK(m.u.odometry.s[c - 1].offset_ms < ZL_NODE_ODOM_SPAN_MS, "span %u ms",
              m.u.odometry.s[c - 1].offset_ms);
    } else if (t == ZL_OBSERVATIONS) {
        obs_msgs++;
        obs_items += m.u.observations.count;
        CHECK(m.u.observations.count <= 11, "observations count");
    } else if (t == ZL_RANGES) {
        range_msgs++;
        range_items += m.u.ranges.count;
        CHECK(m.u.ranges.count <= 11, "ranges count");
        CHECK(m.u.ranges.quality_kind != ZL_QUALITY_NONE, "ranges quality kind");
    }
    return 0;
}

int main(void)
{
    zl_node_t n;
    zl_hello_t hello;
    zl_obs_item_t items[25];
    zl_range_item_t uwb[14], rssi[3];
    uint32_t t = 0xFFFFFFFFUL - 3000UL; /* the robot clock wraps 3 s into the run */
    unsigned k, frames = 0, samples = 0;
    memset(&hello, 0, sizeof hello);
    hello.max_range_mm = 6000;
    hello.fov_mrad = 1047;
    hello.odom_rate_hz = 67;
    hello.start_x_mm = ZL_INVALID_I32;
    hello.start_y_mm = ZL_INVALID_I32;
    hello.start_yaw_mrad = ZL_INVALID_I16;
    zl_node_init(&n, 7);
    n.seq = 65500; /* the sequence wraps too */
    CHECK(zl_node_hello(&n, t, &hello) == ZL_HELLO_SIZE, "hello");
    for (k = 0; k < 25; k++) {
        items[k].subject_id = (uint8_t)(k + 1);
        items[k].kind = ZL_LANDMARK;
        items[k].range_mm = (uint16_t)(1000 + 10 * k);
        items[k].bearing_mrad = (int16_t)(100 * (int)k - 1200);
    }
    for (k = 0; k < 14; k++) {
        uwb[k].subject_id = (uint8_t)(k < 11 ? 100 + k : k - 10); /* 11 anchors, 3 robots */
        uwb[k].kind = k < 11 ? ZL_LANDMARK : ZL_ROBOT;
        uwb[k].range_mm = (uint16_t)(800 + 500 * k);
        uwb[k].quality = 100; /* sigma 0.1 m */
    }
    for (k = 0; k < 3; k++) {
        rssi[k].subject_id = (uint8_t)(200 + k);
        rssi[k].kind = ZL_LANDMARK;
        rssi[k].range_mm = (uint16_t)(3000 * (k + 1));
        rssi[k].quality = (int16_t)(-6000 - 1000 * (int)k); /* -60, -70, -80 dBm */
    }
    for (k = 0; k < 1000; k++, t += 15) { /* 15 s at ~67 Hz */
        zl_node_odometry(&n, t, 300, -20);
        samples++;
        zl_node_poll(&n, t + 5);
        if (k % 26 == 0) {
            zl_node_observations(&n, t, items, (uint8_t)(1 + k % 25));
            frames++;
        }
        if (k % 13 == 5) {
            CHECK(zl_node_ranges(&n, t, ZL_QUALITY_SIGMA, uwb, (uint8_t)(1 + k % 14)) > 0,
                  "uwb ranges");
        }
        if (k % 67 == 6) {
            CHECK(zl_node_ranges(&n, t, ZL_QUALITY_RSSI, rssi, 3) > 0, "rssi ranges");
        }
        if (k % 667 == 0) {
            zl_node_status(&n, t, 14400, 0);
        }
    }
    zl_node_poll(&n, t + 1000);
    CHECK(n.sent == messages, "sent %u, radio saw %u", n.sent, messages);
    CHECK(obs_items > frames, "observations were split");
    CHECK(odo_msgs * 11 >= samples, "odometry batches");
    CHECK(range_msgs > 77 && range_items > range_msgs, "ranges were sent and split");
    printf("node: %u messages (%u odometry for %u samples, %u observations for %u frames, "
           "%u ranges with %u items)\n",
           messages, odo_msgs, samples, obs_msgs, frames, range_msgs, range_items);
    printf("%u passed, %u failed\n", failures ? 0u : 1u, failures ? 1u : 0u);
    return failures ? 1 : 0;
}
