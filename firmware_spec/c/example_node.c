/* An example robot-node message loop on the zigloc codec (informative).
 *
 * - Odometry: samples are batched into one message, sent when it holds 11 samples or when its
 *   first sample is 150 ms old (call zl_node_poll() from a timer, e.g. every 10 ms).
 * - Observations: one sensor frame is split into messages of at most 11 items, all with the
 *   frame's time. Range-only sensors (UWB two-way ranging, RSSI) do the same with ranges
 *   messages, one quality kind per frame (zl_node_ranges()).
 * - Sequence numbers: +1 per message of any type, wrapping 65535 -> 0 (uint16_t arithmetic).
 * - Clock: t_ms is the robot's millisecond clock; offsets are unsigned differences, so the
 *   2^32 ms wrap needs no special case.
 *
 * Written against zl_radio_send(), which the integrator supplies. With Z-Stack it is, e.g.:
 *
 *   int8_t zl_radio_send(const uint8_t *payload, uint8_t len) {
 *       afAddrType_t dst = { .addr.shortAddr = 0x0000, .addrMode = afAddr16Bit,
 *                            .endPoint = ZL_ENDPOINT };
 *       return AF_DataRequest(&dst, &zigloc_epDesc, ZL_CLUSTER_ID, len, (uint8 *)payload,
 *                             &zigloc_transId, AF_DISCV_ROUTE, AF_DEFAULT_RADIUS)
 *              == afStatus_SUCCESS ? 0 : -1;
 *   }
 */
#include "example_node.h"

/* One buffer for every message: 80 bytes of XDATA on the 8051, not 80 bytes of stack. */
static uint8_t tx_buf[ZL_MAX_MESSAGE];

static void header(zl_node_t *n, zl_header_t *h, uint32_t t_ms)
{
    h->robot_id = n->robot_id;
    h->seq = n->seq;
    h->t_ms = t_ms;
}

static int16_t send(zl_node_t *n, int16_t len)
{
    if (len < 0) {
        return len;
    }
    n->seq++; /* a sequence number is used once the message exists, sent or not */
    if (zl_radio_send(tx_buf, (uint8_t)len) != 0) {
        n->send_failures++;
        return ZL_NODE_E_RADIO;
    }
    n->sent++;
    return len;
}

void zl_node_init(zl_node_t *n, uint8_t robot_id)
{
    n->robot_id = robot_id;
    n->seq = 0;
    n->odo.count = 0;
    n->sent = 0;
    n->send_failures = 0;
    n->odom_dropped = 0;
}

int16_t zl_node_hello(zl_node_t *n, uint32_t now_ms, const zl_hello_t *info)
{
    static zl_hello_t m;
    m = *info;
    header(n, &m.h, now_ms);
    return send(n, zl_encode_hello(&m, tx_buf, sizeof tx_buf));
}

static int16_t flush_odometry(zl_node_t *n)
{
    int16_t r;
    if (n->odo.count == 0u) {
        return 0;
    }
    n->odo.h.seq = n->seq;
    r = send(n, zl_encode_odometry(&n->odo, tx_buf, sizeof tx_buf));
    if (r < 0) {
        n->odom_dropped = (uint16_t)(n->odom_dropped + n->odo.count);
    }
    n->odo.count = 0;
    return r;
}

int16_t zl_node_odometry(zl_node_t *n, uint32_t now_ms, int16_t v_mm_s, int16_t w_mrad_s)
{
    zl_odom_sample_t *s;
    int16_t r = 0;
    if (n->odo.count && (uint32_t)(now_ms - n->odo.h.t_ms) >= ZL_NODE_ODOM_SPAN_MS) {
        r = flush_odometry(n); /* this sample would stretch the batch past its span */
    }
    if (n->odo.count == 0u) {
        header(n, &n->odo.h, now_ms);
    }
    s = &n->odo.s[n->odo.count++];
    s->offset_ms = (uint16_t)(now_ms - n->odo.h.t_ms); /* unsigned: wrap-safe */
    s->v_mm_s = v_mm_s;
    s->w_mrad_s = w_mrad_s;
    if (n->odo.count == ZL_MAX_ITEMS) {
        r = flush_odometry(n);
    }
    return r;
}

int16_t zl_node_poll(zl_node_t *n, uint32_t now_ms)
{
    if (n->odo.count && (uint32_t)(now_ms - n->odo.h.t_ms) >= ZL_NODE_ODOM_SPAN_MS) {
        return flush_odometry(n);
    }
    return 0;
}

int16_t zl_node_observations(zl_node_t *n, uint32_t frame_ms, const zl_obs_item_t *items,
                             uint8_t count)
{
    static zl_observations_t m;
    uint8_t done = 0, k;
    int16_t r = 0;
    while (done < count) {
        header(n, &m.h, frame_ms);
        k = (uint8_t)(count - done);
        m.count = k > ZL_MAX_ITEMS ? (uint8_t)ZL_MAX_ITEMS : k;
        for (k = 0; k < m.count; k++) {
            m.item[k] = items[done + k];
        }
        done = (uint8_t)(done + m.count);
        r = send(n, zl_encode_observations(&m, tx_buf, sizeof tx_buf));
        if (r < 0 && r != ZL_NODE_E_RADIO) {
            return r; /* an item the gateway would reject: a firmware bug, say so */
        }
    }
    return r;
}

int16_t zl_node_ranges(zl_node_t *n, uint32_t frame_ms, uint8_t quality_kind,
                       const zl_range_item_t *items, uint8_t count) ZL_REENTRANT
{
    static zl_ranges_t m;
    uint8_t done = 0, k;
    int16_t r = 0;
    m.quality_kind = quality_kind;
    while (done < count) {
        header(n, &m.h, frame_ms);
        k = (uint8_t)(count - done);
        m.count = k > ZL_MAX_ITEMS ? (uint8_t)ZL_MAX_ITEMS : k;
        for (k = 0; k < m.count; k++) {
            m.item[k] = items[done + k];
        }
        done = (uint8_t)(done + m.count);
        r = send(n, zl_encode_ranges(&m, tx_buf, sizeof tx_buf));
        if (r < 0 && r != ZL_NODE_E_RADIO) {
            return r; /* an item the gateway would reject: a firmware bug, say so */
        }
    }
    return r;
}

int16_t zl_node_status(zl_node_t *n, uint32_t now_ms, uint16_t battery_mv, uint16_t errors)
{
    static zl_status_t m;
    header(n, &m.h, now_ms);
    m.battery_mv = battery_mv;
    m.error_flags = errors;
    m.odom_dropped = n->odom_dropped;
    m.tx_retries = n->send_failures;
    return send(n, zl_encode_status(&m, tx_buf, sizeof tx_buf));
}
