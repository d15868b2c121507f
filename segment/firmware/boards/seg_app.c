/*
 * seg_app.c - the portable segment application: UART frames in, the 1 kHz tick, frames out.
 * See seg_board.h. It is host/seg_sil.c's loop without the POSIX parts, so a board and the host
 * SIL answer the same frames the same way; the frame work is spread over ticks (seg_board.h).
 */
#include "seg_board.h"

#include <string.h>

static void clear_msg(seg_msg_t *msg)
{
    msg->hdr.type = 0u;
    msg->hdr.segment_id = 0u;
    msg->hdr.length = 0u;
    msg->hdr.seq = 0u;
    msg->hdr.stamp_ns = 0u;
    msg->samples = NULL;
    msg->samples_cap = 0u;
    msg->rejected = NULL;
    msg->rejected_cap = 0u;
}

/* A frame down the line: a leading delimiter (a frame cut short by a pulled cable never swallows
 * this one), COBS, the closing delimiter. */
static void send_frame(seg_app_t *app, const uint8_t *frame, size_t n)
{
    const size_t m = n ? seg_cobs_encode(frame, n, app->tx_frame + 1, sizeof app->tx_frame - 2u) : 0u;
    if (m == 0u) {
        app->tx_dropped += 1u;
        return;
    }
    app->tx_frame[0] = 0u;
    app->tx_frame[m + 1u] = 0u;
    seg_board_uart_send(app->tx_frame, m + 2u);
}

static uint16_t watchdog_ms(const seg_params_t *p)
{
    return (uint16_t)((float)p->watchdog_ticks * p->dt_s * 1e3f + 0.5f);
}

static void handle_config(seg_app_t *app, const seg_msg_t *msg)
{
    const seg_config_t *c = &msg->body.config;
    const seg_params_t *p = &app->ctrl.params;
    seg_app_reply_t *r;
    if (c->op == SEG_CONFIG_WRITE) {
        seg_params_t q = app->ctrl.params;
        q.gamma = c->gamma;
        q.a1m = c->a1m;
        q.a2m = c->a2m;
        q.bm = c->bm;
        q.hold_s = c->hold_s;
        q.uc_limit = c->uc_limit;
        q.duty_min = c->duty_min;
        q.duty_max = c->duty_max;
        q.theta_min = c->theta_min;
        q.theta_max = c->theta_max;
        q.gamma_bias = c->gamma_bias; /* the adaptive law's gains (wire format v3) */
        q.gamma_lyapunov = c->gamma_lyapunov;
        q.normalization = c->normalization;
        q.sigma = c->sigma;
        q.split = c->split;
        q.bias_limit = c->bias_limit;
        q.theta_init = q.theta_init < q.theta_min ? q.theta_min : (q.theta_init > q.theta_max ? q.theta_max : q.theta_init);
        q.watchdog_ticks = (uint32_t)((float)c->watchdog_ms * 1e-3f / q.dt_s + 0.5f);
        if (seg_set_params(&app->ctrl, &q) != SEG_CTRL_OK) {
            app->config_refused += 1u; /* no answer: the bridge answers the query with an error */
            return;
        }
    }
    if (app->reply_count == SEG_APP_REPLIES) {
        app->replies_dropped += 1u;
        return;
    }
    /* the settings as they are now (a later write does not change this answer) */
    r = &app->replies[(app->reply_first + app->reply_count) % SEG_APP_REPLIES];
    app->reply_count += 1u;
    r->seq = msg->hdr.seq;
    r->config.op = SEG_CONFIG_APPLIED;
    r->config.watchdog_ms = watchdog_ms(p);
    r->config.gamma = p->gamma;
    r->config.a1m = p->a1m;
    r->config.a2m = p->a2m;
    r->config.bm = p->bm;
    r->config.hold_s = p->hold_s;
    r->config.uc_limit = p->uc_limit;
    r->config.duty_min = p->duty_min;
    r->config.duty_max = p->duty_max;
    r->config.theta_min = p->theta_min;
    r->config.theta_max = p->theta_max;
    r->config.gamma_bias = p->gamma_bias;
    r->config.gamma_lyapunov = p->gamma_lyapunov;
    r->config.normalization = p->normalization;
    r->config.sigma = p->sigma;
    r->config.split = p->split;
    r->config.bias_limit = p->bias_limit;
}

/* One decoded frame; returns 1 when it was refused as a setpoint (telemetry flags it). */
static int handle_frame(seg_app_t *app, const uint8_t *frame, size_t n)
{
    seg_msg_t msg;
    clear_msg(&msg);
    if (n >= 4u && frame[3] == SEG_CONFIG) {
        if (seg_rx_feed(&app->config, frame, n, &msg) == SEG_OK) {
            handle_config(app, &msg);
        }
        return 0;
    }
    if (seg_rx_feed(&app->setpoints, frame, n, &msg) != SEG_OK) {
        return 1;
    }
    (void)seg_offer_setpoint(&app->ctrl, msg.body.setpoint.value, msg.body.setpoint.u_ff, msg.hdr.seq);
    return 0;
}

int seg_app_init(seg_app_t *app, const seg_params_t *params, uint16_t segment_id, uint32_t telemetry_every)
{
    int err;
    if (telemetry_every < 1u || telemetry_every > SEG_APP_MAX_BATCH) {
        return SEG_APP_ERR_TELEMETRY;
    }
    memset(app, 0, sizeof *app); /* every queue, batch and counter empty */
    err = seg_init(&app->ctrl, params);
    if (err != SEG_CTRL_OK) {
        return err;
    }
    seg_rx_init(&app->setpoints, SEG_SETPOINT, segment_id, params->horizon_ticks ? SEG_MODE_XD : SEG_MODE_UC, 1u);
    seg_rx_init(&app->config, SEG_CONFIG, segment_id, 0u, 0u);
    seg_splitter_init(&app->splitter, app->rx_frame, sizeof app->rx_frame);
    app->telemetry_every = telemetry_every;
    app->segment_id = segment_id;
    return SEG_CTRL_OK;
}

void seg_app_receive_frame(seg_app_t *app, const uint8_t *encoded, size_t n)
{
    size_t decoded = 0u;
    if (seg_cobs_decode(encoded, n, app->decoded, sizeof app->decoded, &decoded) != SEG_COBS_OK) {
        app->cobs_invalid += 1u;
        app->batch_flags |= SEG_FLAG_SETPOINT_REJECTED;
    } else if (handle_frame(app, app->decoded, decoded)) {
        app->batch_flags |= SEG_FLAG_SETPOINT_REJECTED;
    }
}

void seg_app_receive(seg_app_t *app, const uint8_t *bytes, size_t n)
{
    size_t off = 0u;
    while (off < n) {
        const uint8_t *frame = NULL;
        size_t len = 0u;
        off += seg_splitter_feed(&app->splitter, bytes + off, n - off, &frame, &len);
        if (frame != NULL) {
            seg_app_receive_frame(app, frame, len); /* the frame stays valid until the next feed */
        }
    }
}

void seg_app_counters(const seg_app_t *app, uint32_t out[SEG_APP_N_COUNTERS])
{
    uint32_t r;
    for (r = 0u; r < SEG_N_REASONS; ++r) {
        out[r] = app->setpoints.counters.rejected[r];
        out[SEG_APP_C_CONFIG + r] = app->config.counters.rejected[r];
    }
    out[SEG_APP_C_COBS] = app->cobs_invalid;
    out[SEG_APP_C_OVERFLOW] = app->splitter.overflows;
    out[SEG_APP_C_REFUSED] = app->config_refused;
    out[SEG_APP_C_UART_DROPPED] = app->uart_dropped;
    out[SEG_APP_C_TELEMETRY_DROPPED] = app->telemetry_dropped;
    out[SEG_APP_C_REPLIES_DROPPED] = app->replies_dropped;
}

/* The batch just filled waits for its encoding (a batch still waiting is replaced). */
static void finish_batch(seg_app_t *app, const seg_output_t *out)
{
    seg_telemetry_t *t = &app->waiting;
    if (out->flags & SEG_OUT_SAFE) {
        app->batch_flags |= SEG_FLAG_SAFE;
    }
    if (t->count != 0u) {
        app->telemetry_dropped += 1u;
    }
    t->first_tick = app->batch_first;
    t->count = (uint16_t)app->in_batch;
    t->flags = (uint16_t)app->batch_flags;
    t->last_setpoint_seq = app->ctrl.last_seq;
    t->applied_tick = app->ctrl.applied_tick;
    app->waiting_stamp_ns = seg_board_now_ns();
    app->fill ^= 1u;
    app->in_batch = 0u;
    app->batch_flags = 0u;
}

static void encode_telemetry(seg_app_t *app)
{
    app->telemetry_seq += 1u;
    app->frame_len = seg_encode_telemetry(app->frame, sizeof app->frame, app->segment_id, app->telemetry_seq,
                                          app->waiting_stamp_ns, &app->waiting, app->batch[app->fill ^ 1u]);
    app->waiting.count = 0u;
    if (app->frame_len == 0u) {
        app->tx_dropped += 1u;
    }
}

static void send_reply(seg_app_t *app)
{
    const seg_app_reply_t *r = &app->replies[app->reply_first];
    uint8_t buf[SEG_CONFIG_FRAME_SIZE];
    const size_t m = seg_encode_config(buf, sizeof buf, app->segment_id, r->seq, seg_board_now_ns(), &r->config);
    app->reply_first = (app->reply_first + 1u) % SEG_APP_REPLIES;
    app->reply_count -= 1u;
    send_frame(app, buf, m);
}

static void encode_diagnostics(seg_app_t *app)
{
    const seg_ctrl_t *c = &app->ctrl;
    seg_diagnostics_t d;
    uint32_t counters[SEG_APP_N_COUNTERS];
    seg_app_counters(app, counters);
    d.ticks = c->tick;
    d.missed_ticks = app->missed_ticks;
    d.watchdog_trips = c->trips;
    d.applied_setpoints = c->applied;
    d.lateness_p50_us = -1.0f; /* the timer interrupt's lateness is the board's to measure */
    d.lateness_p99_us = -1.0f;
    d.lateness_max_us = -1.0f;
    d.setpoint_latency_p50_us = -1.0f; /* needs the coordinator's clock */
    d.setpoint_latency_p99_us = -1.0f;
    d.state = (uint8_t)(!c->ever_set ? SEG_STATE_WAITING : (c->safe ? SEG_STATE_SAFE : SEG_STATE_RUNNING));
    d.n_rejected = (uint16_t)SEG_APP_N_COUNTERS;
    app->frame_len = seg_encode_diagnostics(app->frame, sizeof app->frame, app->segment_id, 0u, seg_board_now_ns(),
                                            &d, counters);
    if (app->frame_len == 0u) {
        app->tx_dropped += 1u;
    }
}

/* A frame just encoded into app->frame goes out now when it is short, else at the next tick. */
static void flush_short(seg_app_t *app)
{
    if (app->frame_len != 0u && app->frame_len <= SEG_APP_SHORT_FRAME) {
        send_frame(app, app->frame, app->frame_len);
        app->frame_len = 0u;
    }
}

/* At most one piece of frame work per tick, the pending frame first (see seg_board.h). */
static void frame_work(seg_app_t *app)
{
    if (app->frame_len != 0u) {
        send_frame(app, app->frame, app->frame_len);
        app->frame_len = 0u;
    } else if (app->waiting.count != 0u) {
        encode_telemetry(app);
        flush_short(app);
    } else if (app->reply_count != 0u) {
        send_reply(app);
    } else if (app->diagnostics_due) {
        app->diagnostics_due = 0u;
        encode_diagnostics(app);
        flush_short(app);
    }
}

seg_output_t seg_app_tick(seg_app_t *app)
{
    const float x = seg_board_read_angle();
    const seg_output_t out = seg_update(&app->ctrl, x);
    seg_sample_t *s;
    if (out.flags & SEG_OUT_TRIPPED) {
        seg_rx_resync(&app->setpoints); /* a new coordinator may restart its seq */
    }
    seg_board_write_duty(out.duty);
    if (app->in_batch == 0u) {
        app->batch_first = out.tick;
    }
    s = &app->batch[app->fill][app->in_batch];
    s->x = out.x;
    s->x_m = out.x_m;
    s->v_m = out.v_m;
    s->theta = out.theta;
    s->u_c = out.u_c;
    s->duty = out.duty;
    app->in_batch += 1u;
    if (out.flags & SEG_OUT_TRIPPED) {
        app->batch_flags |= SEG_FLAG_WATCHDOG_TRIPPED;
    }
    if (out.flags & SEG_OUT_SENSOR_FAULT) {
        app->batch_flags |= SEG_FLAG_SENSOR_FAULT;
    }
    if (app->in_batch >= app->telemetry_every) {
        finish_batch(app, &out);
    }
    if (out.tick % SEG_APP_DIAGNOSTICS_EVERY == SEG_APP_DIAGNOSTICS_PHASE) {
        app->diagnostics_due = 1u;
    }
    frame_work(app);
    return out;
}
