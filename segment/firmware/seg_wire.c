/* seg_wire: wire format v3 codec for segment MCUs; see seg_wire.h and docs/protocol.md. */
#include "seg_wire.h"

/* float must be IEEE 754 binary32 (4 bytes); a compile error otherwise. */
typedef char seg_wire_float_is_32_bits[(sizeof(float) == 4u) ? 1 : -1];

/* CRC-32 (reflected 0xEDB88320), 4 bits per step: 16 words of table instead of 256. */
static const uint32_t crc_nibble[16] = {
    0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u, 0x4DB26158u, 0x5005713Cu,
    0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu, 0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu,
};

uint32_t seg_crc32_update(uint32_t crc, const uint8_t *data, size_t n) {
    uint32_t c = crc ^ 0xFFFFFFFFu;
    size_t i;
    for (i = 0; i < n; i++) {
        c ^= data[i];
        c = (c >> 4) ^ crc_nibble[c & 15u];
        c = (c >> 4) ^ crc_nibble[c & 15u];
    }
    return c ^ 0xFFFFFFFFu;
}

uint32_t seg_crc32(const uint8_t *data, size_t n) { return seg_crc32_update(0u, data, n); }

const char *seg_reason_name(int reason) {
    static const char *const names[SEG_N_REASONS + 1u] = {
        "ok", "short", "magic", "version", "type", "length", "crc", "non_finite", "out_of_range", "stale", "segment",
        "mode",
    };
    return (reason >= 0 && reason <= (int)SEG_N_REASONS) ? names[reason] : "?";
}

/* -- little-endian fields, byte by byte -- */

static uint16_t rd16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static uint32_t rd32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static uint64_t rd64(const uint8_t *p) { return (uint64_t)rd32(p) | ((uint64_t)rd32(p + 4) << 32); }

static void wr16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void wr32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static void wr64(uint8_t *p, uint64_t v) {
    wr32(p, (uint32_t)(v & 0xFFFFFFFFu));
    wr32(p + 4, (uint32_t)(v >> 32));
}

/* binary32 <-> its bits; union punning is defined in C99 (6.5.2.3, TC3) and needs no string.h */
typedef union {
    uint32_t u;
    float f;
} f32_bits;

static float f32_of(uint32_t bits) {
    f32_bits b;
    b.u = bits;
    return b.f;
}

static uint32_t bits_of(float f) {
    f32_bits b;
    b.f = f;
    return b.u;
}

static float rdf(const uint8_t *p) { return f32_of(rd32(p)); }

static void wrf(uint8_t *p, float v) { wr32(p, bits_of(v)); }

/* NaN or +/-inf: all exponent bits set (on the bits, so -ffast-math cannot fold it away) */
static int non_finite(uint32_t bits) { return (bits & 0x7F800000u) == 0x7F800000u; }

/* -- payload checks, in transport._wire._payload's order -- */

/* Range checks compare IEEE bit patterns as integers, never floats: the verdicts cannot depend on an
 * FPU's flush-to-zero mode (a negative subnormal duty is below 0 everywhere, as in Python), and a core
 * without an FPU calls no soft-float routine. For finite values, f32_key orders like the floats do,
 * with -0 == +0. Bounds are the bits of 0, 1, 10, 50, 100, -100, 1000, 1e5 and 1e7, all exact in binary32. */
#define F32_ZERO 0x00000000u
#define F32_ONE 0x3F800000u
#define F32_10 0x41200000u
#define F32_50 0x42480000u
#define F32_100 0x42C80000u
#define F32_MINUS_100 0xC2C80000u
#define F32_1000 0x447A0000u
#define F32_1E5 0x47C35000u
#define F32_1E7 0x4B189680u
/* The largest float <= pi (0x1.921fb4p+1): |value| <= it iff the value, widened to double, is <=
 * math.pi. float(pi) itself (0x40490FDB) lies just above pi and is rejected, as by Python. */
#define F32_BELOW_PI 0x40490FDAu

static int32_t f32_key(uint32_t bits) {
    int32_t magnitude = (int32_t)(bits & 0x7FFFFFFFu);
    return (bits & 0x80000000u) ? -magnitude : magnitude;
}

static seg_reason_t check_setpoint(const uint8_t *p, uint16_t len) {
    uint32_t bits, u_ff;
    uint16_t horizon;
    if (len != SEG_SETPOINT_PAYLOAD) return SEG_E_LENGTH;
    if (p[1] != 0u) return SEG_E_OUT_OF_RANGE; /* flags */
    bits = rd32(p + 4);
    u_ff = rd32(p + 8);
    if (non_finite(bits) || non_finite(u_ff)) return SEG_E_NON_FINITE;
    if (p[0] != SEG_MODE_UC && p[0] != SEG_MODE_XD) return SEG_E_OUT_OF_RANGE;
    horizon = rd16(p + 2);
    if (horizon < 1u || horizon > SEG_MAX_HORIZON_TICKS) return SEG_E_OUT_OF_RANGE;
    /* |value| <= bound: magnitudes of finite floats order as unsigned integers */
    if ((bits & 0x7FFFFFFFu) > (p[0] == SEG_MODE_UC ? F32_100 : F32_BELOW_PI)) return SEG_E_OUT_OF_RANGE;
    if ((u_ff & 0x7FFFFFFFu) > F32_100) return SEG_E_OUT_OF_RANGE; /* |u_ff| <= 100 duty units, either mode */
    return SEG_OK;
}

static seg_reason_t check_telemetry(const uint8_t *p, uint16_t len) {
    uint16_t count, j;
    unsigned k;
    int duty_bad = 0;
    if (len < SEG_TELEMETRY_HEAD) return SEG_E_LENGTH;
    count = rd16(p + 4);
    if ((uint32_t)len != SEG_TELEMETRY_HEAD + SEG_TELEMETRY_SAMPLE * (uint32_t)count) return SEG_E_LENGTH;
    if (count < 1u || count > SEG_MAX_TELEMETRY_SAMPLES) return SEG_E_OUT_OF_RANGE;
    if (((uint32_t)rd16(p + 6) & ~(uint32_t)SEG_TELEMETRY_FLAGS) != 0u) return SEG_E_OUT_OF_RANGE;
    /* every float finite first (non_finite wins over a bad duty anywhere), then duty in [0, 100] */
    for (j = 0; j < count; j++) {
        const uint8_t *q = p + SEG_TELEMETRY_HEAD + SEG_TELEMETRY_SAMPLE * (uint32_t)j;
        int32_t duty;
        for (k = 0; k < 6u; k++) {
            if (non_finite(rd32(q + 4u * k))) return SEG_E_NON_FINITE;
        }
        duty = f32_key(rd32(q + 20));
        if (duty < 0 || duty > (int32_t)F32_100) duty_bad = 1;
    }
    return duty_bad ? SEG_E_OUT_OF_RANGE : SEG_OK;
}

/* config floats from payload offset 4: gamma a1m a2m bm hold_s uc_limit duty_min duty_max theta_min theta_max,
 * then (v3) the law's gamma_bias gamma_lyapunov normalization sigma split bias_limit */
#define CONFIG_FLOATS 16u
#define CONFIG_SPLIT 14u /* index of split: 0 or 1 */
static const uint32_t config_low[CONFIG_FLOATS] = {F32_ZERO, F32_ZERO, F32_ZERO, F32_ZERO, F32_ZERO, F32_ZERO,
                                                   F32_ZERO, F32_ZERO, F32_MINUS_100, F32_MINUS_100, F32_ZERO, F32_ZERO,
                                                   F32_ZERO, F32_ZERO, F32_ZERO, F32_ZERO};
static const uint32_t config_high[CONFIG_FLOATS] = {F32_1E5, F32_1E7, F32_1E5, F32_1E5, F32_10, F32_50,
                                                    F32_100, F32_100, F32_100, F32_100, F32_1E5, F32_1E5,
                                                    F32_1E5, F32_1000, F32_ONE, F32_50};
static const uint8_t config_low_inclusive[CONFIG_FLOATS] = {1, 0, 0, 0, 1, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1};

static seg_reason_t check_config(const uint8_t *p, uint16_t len) {
    unsigned k;
    uint16_t watchdog;
    int32_t split;
    if (len != SEG_CONFIG_PAYLOAD) return SEG_E_LENGTH;
    if (p[1] != 0u) return SEG_E_OUT_OF_RANGE; /* reserved */
    for (k = 0; k < CONFIG_FLOATS; k++) {
        if (non_finite(rd32(p + 4u + 4u * k))) return SEG_E_NON_FINITE;
    }
    if (p[0] < SEG_CONFIG_READ || p[0] > SEG_CONFIG_APPLIED) return SEG_E_OUT_OF_RANGE;
    if (p[0] == SEG_CONFIG_READ) return SEG_OK; /* a read checks nothing else */
    watchdog = rd16(p + 2);
    if (watchdog < 1u || watchdog > 60000u) return SEG_E_OUT_OF_RANGE;
    for (k = 0; k < CONFIG_FLOATS; k++) {
        int32_t v = f32_key(rd32(p + 4u + 4u * k)), low = f32_key(config_low[k]);
        int low_ok = config_low_inclusive[k] ? (v >= low) : (v > low);
        if (!low_ok || v > f32_key(config_high[k])) return SEG_E_OUT_OF_RANGE;
    }
    split = f32_key(rd32(p + 4u + 4u * CONFIG_SPLIT)); /* in [0, 1]: -0, +0 or 1 */
    if (split != 0 && split != (int32_t)F32_ONE) return SEG_E_OUT_OF_RANGE;
    return SEG_OK;
}

static seg_reason_t check_diagnostics(const uint8_t *p, uint16_t len) {
    unsigned k;
    if (len < SEG_DIAGNOSTICS_HEAD) return SEG_E_LENGTH;
    if ((uint32_t)len != SEG_DIAGNOSTICS_HEAD + 4u * (uint32_t)rd16(p + 38)) return SEG_E_LENGTH;
    for (k = 0; k < 5u; k++) {
        if (non_finite(rd32(p + 16u + 4u * k))) return SEG_E_NON_FINITE;
    }
    if (p[36] > SEG_STATE_SAFE || p[37] != 0u) return SEG_E_OUT_OF_RANGE;
    return SEG_OK;
}

static seg_reason_t check_payload(uint8_t type, const uint8_t *p, uint16_t len) {
    switch (type) {
    case SEG_SETPOINT: return check_setpoint(p, len);
    case SEG_TELEMETRY: return check_telemetry(p, len);
    case SEG_CONFIG: return check_config(p, len);
    case SEG_DIAGNOSTICS: return check_diagnostics(p, len);
    default: return SEG_E_TYPE;
    }
}

/* -- decoding -- */

static void parse(const uint8_t *f, seg_msg_t *out) {
    const uint8_t *p = f + SEG_HEADER_SIZE;
    size_t j;
    out->hdr.type = f[3];
    out->hdr.segment_id = rd16(f + 4);
    out->hdr.length = rd16(f + 6);
    out->hdr.seq = rd32(f + 8);
    out->hdr.stamp_ns = rd64(f + 12);
    switch (f[3]) {
    case SEG_SETPOINT: {
        seg_setpoint_t *s = &out->body.setpoint;
        s->mode = p[0];
        s->horizon = rd16(p + 2);
        s->value = rdf(p + 4);
        s->u_ff = rdf(p + 8);
        break;
    }
    case SEG_TELEMETRY: {
        seg_telemetry_t *t = &out->body.telemetry;
        t->first_tick = rd32(p);
        t->count = rd16(p + 4);
        t->flags = rd16(p + 6);
        t->last_setpoint_seq = rd32(p + 8);
        t->applied_tick = rd32(p + 12);
        for (j = 0; out->samples != NULL && j < out->samples_cap && j < t->count; j++) {
            const uint8_t *q = p + SEG_TELEMETRY_HEAD + SEG_TELEMETRY_SAMPLE * j;
            seg_sample_t *s = &out->samples[j];
            s->x = rdf(q);
            s->x_m = rdf(q + 4);
            s->v_m = rdf(q + 8);
            s->theta = rdf(q + 12);
            s->u_c = rdf(q + 16);
            s->duty = rdf(q + 20);
        }
        break;
    }
    case SEG_CONFIG: {
        seg_config_t *c = &out->body.config;
        c->op = p[0];
        c->watchdog_ms = rd16(p + 2);
        c->gamma = rdf(p + 4);
        c->a1m = rdf(p + 8);
        c->a2m = rdf(p + 12);
        c->bm = rdf(p + 16);
        c->hold_s = rdf(p + 20);
        c->uc_limit = rdf(p + 24);
        c->duty_min = rdf(p + 28);
        c->duty_max = rdf(p + 32);
        c->theta_min = rdf(p + 36);
        c->theta_max = rdf(p + 40);
        c->gamma_bias = rdf(p + 44);
        c->gamma_lyapunov = rdf(p + 48);
        c->normalization = rdf(p + 52);
        c->sigma = rdf(p + 56);
        c->split = rdf(p + 60);
        c->bias_limit = rdf(p + 64);
        break;
    }
    default: { /* SEG_DIAGNOSTICS: check_payload let nothing else through */
        seg_diagnostics_t *d = &out->body.diagnostics;
        d->ticks = rd32(p);
        d->missed_ticks = rd32(p + 4);
        d->watchdog_trips = rd32(p + 8);
        d->applied_setpoints = rd32(p + 12);
        d->lateness_p50_us = rdf(p + 16);
        d->lateness_p99_us = rdf(p + 20);
        d->lateness_max_us = rdf(p + 24);
        d->setpoint_latency_p50_us = rdf(p + 28);
        d->setpoint_latency_p99_us = rdf(p + 32);
        d->state = p[36];
        d->n_rejected = rd16(p + 38);
        for (j = 0; out->rejected != NULL && j < out->rejected_cap && j < d->n_rejected; j++) {
            out->rejected[j] = rd32(p + SEG_DIAGNOSTICS_HEAD + 4u * j);
        }
        break;
    }
    }
}

static seg_reason_t decode(const uint8_t *f, size_t n, seg_msg_t *out) {
    uint16_t len;
    seg_reason_t r;
    if (f == NULL || n < SEG_FRAME_OVERHEAD) return SEG_E_SHORT;
    if (f[0] != SEG_MAGIC0 || f[1] != SEG_MAGIC1) return SEG_E_MAGIC;
    if (f[2] != SEG_VERSION) return SEG_E_VERSION;
    if (f[3] < SEG_SETPOINT || f[3] > SEG_DIAGNOSTICS) return SEG_E_TYPE;
    len = rd16(f + 6);
    if (n - SEG_FRAME_OVERHEAD != (size_t)len) return SEG_E_LENGTH;
    if (rd32(f + SEG_HEADER_SIZE + len) != seg_crc32(f, SEG_HEADER_SIZE + (size_t)len)) return SEG_E_CRC;
    r = check_payload(f[3], f + SEG_HEADER_SIZE, len);
    if (r == SEG_OK && out != NULL) parse(f, out);
    return r;
}

static void count(seg_counters_t *c, seg_reason_t r) {
    if (c == NULL) return;
    if (r == SEG_OK) {
        c->accepted++;
    } else if ((unsigned)r <= SEG_N_REASONS) {
        c->rejected[(unsigned)r - 1u]++;
    }
}

seg_reason_t seg_decode(const uint8_t *data, size_t n, seg_msg_t *out, seg_counters_t *counters) {
    seg_reason_t r = decode(data, n, out);
    count(counters, r);
    return r;
}

/* -- encoding -- */

/* Room for a frame of payload length len, which must fit its u16. */
static int fits(size_t cap, uint32_t len) {
    return len <= 0xFFFFu && cap >= SEG_FRAME_OVERHEAD && cap - SEG_FRAME_OVERHEAD >= (size_t)len;
}

/* The payload is in buf[20 ..]: write header and CRC, then check the payload as a receiver would. */
static size_t seal(uint8_t *buf, uint8_t type, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns, uint16_t len) {
    buf[0] = SEG_MAGIC0;
    buf[1] = SEG_MAGIC1;
    buf[2] = SEG_VERSION;
    buf[3] = type;
    wr16(buf + 4, segment_id);
    wr16(buf + 6, len);
    wr32(buf + 8, seq);
    wr64(buf + 12, stamp_ns);
    wr32(buf + SEG_HEADER_SIZE + len, seg_crc32(buf, SEG_HEADER_SIZE + (size_t)len));
    if (check_payload(type, buf + SEG_HEADER_SIZE, len) != SEG_OK) {
        buf[0] = 0u; /* not a frame: nobody sends it by mistake */
        return 0;
    }
    return SEG_FRAME_OVERHEAD + (size_t)len;
}

size_t seg_encode_setpoint(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                           const seg_setpoint_t *sp) {
    uint8_t *p;
    if (buf == NULL || sp == NULL || !fits(cap, SEG_SETPOINT_PAYLOAD)) return 0;
    p = buf + SEG_HEADER_SIZE;
    p[0] = sp->mode;
    p[1] = 0u;
    wr16(p + 2, sp->horizon);
    wrf(p + 4, sp->value);
    wrf(p + 8, sp->u_ff);
    return seal(buf, SEG_SETPOINT, segment_id, seq, stamp_ns, SEG_SETPOINT_PAYLOAD);
}

size_t seg_encode_telemetry(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                            const seg_telemetry_t *t, const seg_sample_t *samples) {
    uint8_t *p;
    uint32_t len;
    uint16_t j;
    if (buf == NULL || t == NULL || (samples == NULL && t->count != 0u)) return 0;
    if (t->count < 1u || t->count > SEG_MAX_TELEMETRY_SAMPLES) return 0;
    len = SEG_TELEMETRY_HEAD + SEG_TELEMETRY_SAMPLE * (uint32_t)t->count;
    if (!fits(cap, len)) return 0;
    p = buf + SEG_HEADER_SIZE;
    wr32(p, t->first_tick);
    wr16(p + 4, t->count);
    wr16(p + 6, t->flags);
    wr32(p + 8, t->last_setpoint_seq);
    wr32(p + 12, t->applied_tick);
    for (j = 0; j < t->count; j++) {
        uint8_t *q = p + SEG_TELEMETRY_HEAD + SEG_TELEMETRY_SAMPLE * (uint32_t)j;
        const seg_sample_t *s = &samples[j];
        wrf(q, s->x);
        wrf(q + 4, s->x_m);
        wrf(q + 8, s->v_m);
        wrf(q + 12, s->theta);
        wrf(q + 16, s->u_c);
        wrf(q + 20, s->duty);
    }
    return seal(buf, SEG_TELEMETRY, segment_id, seq, stamp_ns, (uint16_t)len);
}

size_t seg_encode_config(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                         const seg_config_t *c) {
    uint8_t *p;
    if (buf == NULL || c == NULL || !fits(cap, SEG_CONFIG_PAYLOAD)) return 0;
    p = buf + SEG_HEADER_SIZE;
    p[0] = c->op;
    p[1] = 0u;
    wr16(p + 2, c->watchdog_ms);
    wrf(p + 4, c->gamma);
    wrf(p + 8, c->a1m);
    wrf(p + 12, c->a2m);
    wrf(p + 16, c->bm);
    wrf(p + 20, c->hold_s);
    wrf(p + 24, c->uc_limit);
    wrf(p + 28, c->duty_min);
    wrf(p + 32, c->duty_max);
    wrf(p + 36, c->theta_min);
    wrf(p + 40, c->theta_max);
    wrf(p + 44, c->gamma_bias);
    wrf(p + 48, c->gamma_lyapunov);
    wrf(p + 52, c->normalization);
    wrf(p + 56, c->sigma);
    wrf(p + 60, c->split);
    wrf(p + 64, c->bias_limit);
    return seal(buf, SEG_CONFIG, segment_id, seq, stamp_ns, SEG_CONFIG_PAYLOAD);
}

size_t seg_encode_diagnostics(uint8_t *buf, size_t cap, uint16_t segment_id, uint32_t seq, uint64_t stamp_ns,
                              const seg_diagnostics_t *d, const uint32_t *rejected) {
    uint8_t *p;
    uint32_t len;
    uint16_t j;
    if (buf == NULL || d == NULL || (rejected == NULL && d->n_rejected != 0u)) return 0;
    len = SEG_DIAGNOSTICS_HEAD + 4u * (uint32_t)d->n_rejected;
    if (!fits(cap, len)) return 0;
    p = buf + SEG_HEADER_SIZE;
    wr32(p, d->ticks);
    wr32(p + 4, d->missed_ticks);
    wr32(p + 8, d->watchdog_trips);
    wr32(p + 12, d->applied_setpoints);
    wrf(p + 16, d->lateness_p50_us);
    wrf(p + 20, d->lateness_p99_us);
    wrf(p + 24, d->lateness_max_us);
    wrf(p + 28, d->setpoint_latency_p50_us);
    wrf(p + 32, d->setpoint_latency_p99_us);
    p[36] = d->state;
    p[37] = 0u;
    wr16(p + 38, d->n_rejected);
    for (j = 0; j < d->n_rejected; j++) wr32(p + SEG_DIAGNOSTICS_HEAD + 4u * (uint32_t)j, rejected[j]);
    return seal(buf, SEG_DIAGNOSTICS, segment_id, seq, stamp_ns, (uint16_t)len);
}

/* -- a receiving segment -- */

int seg_seq_newer(uint32_t seq, uint32_t last) {
    uint32_t d = (uint32_t)(seq - last);
    return d != 0u && d < 0x80000000u;
}

void seg_rx_init(seg_rx_t *rx, uint8_t type, uint16_t segment_id, uint8_t mode, uint8_t sequenced) {
    unsigned k;
    rx->type = type;
    rx->mode = mode;
    rx->sequenced = (uint8_t)(sequenced != 0u);
    rx->has_last = 0u;
    rx->segment_id = segment_id;
    rx->last_seq = 0u;
    rx->lost = 0u;
    rx->counters.accepted = 0u;
    for (k = 0; k < SEG_N_REASONS; k++) rx->counters.rejected[k] = 0u;
}

void seg_rx_resync(seg_rx_t *rx) { rx->has_last = 0u; }

seg_reason_t seg_rx_feed(seg_rx_t *rx, const uint8_t *data, size_t n, seg_msg_t *out) {
    seg_msg_t local;
    seg_reason_t r;
    if (out == NULL) {
        local.samples = NULL;
        local.samples_cap = 0;
        local.rejected = NULL;
        local.rejected_cap = 0;
        out = &local;
    }
    r = decode(data, n, out);
    if (r == SEG_OK && rx->type != 0u && out->hdr.type != rx->type) r = SEG_E_TYPE;
    if (r == SEG_OK && out->hdr.segment_id != rx->segment_id) r = SEG_E_SEGMENT;
    if (r == SEG_OK && rx->mode != 0u && out->hdr.type == SEG_SETPOINT && out->body.setpoint.mode != rx->mode) {
        r = SEG_E_MODE;
    }
    if (r == SEG_OK && rx->sequenced) {
        if (rx->has_last && !seg_seq_newer(out->hdr.seq, rx->last_seq)) {
            r = SEG_E_STALE;
        } else {
            if (rx->has_last) rx->lost += (uint32_t)(out->hdr.seq - rx->last_seq - 1u);
            rx->last_seq = out->hdr.seq;
            rx->has_last = 1u;
        }
    }
    count(&rx->counters, r);
    return r;
}
