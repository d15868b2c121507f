/*
 * Software in the loop: the firmware core (seg_ctrl) and codec (seg_wire, seg_cobs) as a host
 * process on one end of a serial line (a pty in the tests), exactly as a segment MCU would run
 * them, with a simulated actuator standing in for the sensor and the valves.
 *
 * This file is the host's "board support", not part of the portable core: it uses POSIX (the
 * 1 kHz timer is clock_nanosleep, the UART a file descriptor). On a board these hooks are a
 * timer interrupt, the UART driver, the ADC of the curvature sensor and the valve PWM.
 *
 * Per 1 ms tick: read what the UART has (COBS frames -> seg_rx -> seg_offer_setpoint with the
 * setpoint's value and u_ff, config reads/writes answered, the law's gains included), seg_update
 * on the simulated sensor, the duty to the simulated valves, and every `telemetry_every` ticks one
 * telemetry frame (COBS) to the UART. A hung-up line (the
 * cable pulled) is reopened every 100 ms; meanwhile the loop runs on and the watchdog takes the
 * segment to its safe state.
 *
 * Simulated actuator (the sims plant's chain without drift and sensor noise): duty clamp, dead
 * time, u = duty - 50, chamber asymmetry and bias, the soft moment limit, then the exact ZOH
 * core [x, v](n+1) = Phi [x, v](n) + Gamma m(n) with Phi, Gamma given by the caller
 * (sims.discretize). Double precision: it is the world, not the firmware.
 *
 * Usage: seg_sil DEVICE key=value ...   (keys below; unknown keys are an error). SIGTERM/SIGINT
 * end it; the last line on stderr has its counters.
 */
#define _POSIX_C_SOURCE 200809L
#define _DEFAULT_SOURCE /* cfmakeraw */

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "seg_cobs.h"
#include "seg_ctrl.h"
#include "seg_wire.h"

#define MAX_BATCH 100u
#define DELAY_LEN 128u

static volatile sig_atomic_t stop_requested = 0;

static void on_signal(int signum) {
    (void)signum;
    stop_requested = 1;
}

typedef struct {
    double phi[4], gam[2];
    double gain_pos, gain_neg, bias, moment_limit;
    unsigned delay;
    double x, v;
    float line[DELAY_LEN];
} plant_t;

static double soft_limit(double u, double limit) {
    double knee = 0.8 * limit, span = limit - knee, mag = fabs(u);
    double z = mag > knee ? (mag - knee) / span : 0.0;
    double out = mag < knee + span * z / (1.0 + z) ? mag : knee + span * z / (1.0 + z);
    return u < 0.0 ? -out : out;
}

static void plant_step(plant_t *p, float duty, uint32_t tick) {
    float d = duty < 20.0f ? 20.0f : (duty > 80.0f ? 80.0f : duty);
    p->line[tick % DELAY_LEN] = d;
    double u = (double)p->line[(tick - p->delay) % DELAY_LEN] - 50.0;
    u = (u >= 0.0 ? p->gain_pos : p->gain_neg) * u + p->bias;
    double m = soft_limit(u, p->moment_limit);
    double x = p->phi[0] * p->x + p->phi[1] * p->v + p->gam[0] * m;
    double v = p->phi[2] * p->x + p->phi[3] * p->v + p->gam[1] * m;
    p->x = x;
    p->v = v;
}

static uint64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static int open_line(const char *path) {
    int fd = open(path, O_RDWR | O_NOCTTY | O_NONBLOCK);
    if (fd < 0) return -1;
    struct termios t;
    if (tcgetattr(fd, &t) == 0) {
        cfmakeraw(&t);
        tcsetattr(fd, TCSANOW, &t);
    }
    return fd;
}

typedef struct {
    int fd;
    const char *path; /* a device to (re)open, or NULL for an inherited descriptor ("fd:N") */
    uint64_t reopen_at;
    uint32_t dropped_bytes, reopened;
} uart_t;

static void uart_write(uart_t *u, const uint8_t *frame, size_t n) {
    uint8_t enc[SEG_COBS_MAX_ENCODED(SEG_TELEMETRY_FRAME_SIZE(MAX_BATCH)) + 2u];
    size_t m = seg_cobs_encode(frame, n, enc + 1, sizeof enc - 2u);
    if (m == 0 || u->fd < 0) {
        u->dropped_bytes += (uint32_t)n;
        return;
    }
    enc[0] = 0;  /* a leading delimiter: a frame cut by a pulled cable never swallows this one */
    enc[m + 1u] = 0;
    ssize_t w = write(u->fd, enc, m + 2u);
    if (w < 0 || (size_t)w != m + 2u) u->dropped_bytes += (uint32_t)(m + 2u);
}

typedef struct {
    seg_ctrl_t ctrl;
    seg_rx_t rx_setpoint;
    seg_counters_t cfg_counters;
    uint16_t segment_id;
    uint32_t telemetry_seq;
} node_t;

/* Returns 1 when a setpoint frame was refused (telemetry then carries SETPOINT_REJECTED). */
static int handle_frame(node_t *node, uart_t *u, const uint8_t *frame, size_t n) {
    seg_msg_t msg;
    memset(&msg, 0, sizeof msg);
    if (n >= 4u && frame[3] == SEG_CONFIG) {
        if (seg_decode(frame, n, &msg, &node->cfg_counters) != SEG_OK || msg.hdr.segment_id != node->segment_id)
            return 0;
        seg_config_t c = msg.body.config;
        if (c.op == SEG_CONFIG_WRITE) {
            seg_params_t p = node->ctrl.params;
            p.gamma = c.gamma; p.a1m = c.a1m; p.a2m = c.a2m; p.bm = c.bm; p.hold_s = c.hold_s;
            p.uc_limit = c.uc_limit; p.duty_min = c.duty_min; p.duty_max = c.duty_max;
            p.theta_min = c.theta_min; p.theta_max = c.theta_max;
            p.gamma_bias = c.gamma_bias; p.gamma_lyapunov = c.gamma_lyapunov; p.normalization = c.normalization;
            p.sigma = c.sigma; p.split = c.split; p.bias_limit = c.bias_limit;
            p.theta_init = p.theta_init < p.theta_min ? p.theta_min : (p.theta_init > p.theta_max ? p.theta_max : p.theta_init);
            p.watchdog_ticks = (uint32_t)((float)c.watchdog_ms * 1e-3f / p.dt_s + 0.5f);
            if (seg_set_params(&node->ctrl, &p) != SEG_CTRL_OK) return 0;  /* refused: no reply, the bridge says so */
        }
        const seg_params_t *p = &node->ctrl.params;
        seg_config_t out = {SEG_CONFIG_APPLIED, (uint16_t)((float)p->watchdog_ticks * p->dt_s * 1e3f + 0.5f),
                            p->gamma, p->a1m, p->a2m, p->bm, p->hold_s, p->uc_limit, p->duty_min, p->duty_max,
                            p->theta_min, p->theta_max, p->gamma_bias, p->gamma_lyapunov, p->normalization,
                            p->sigma, p->split, p->bias_limit};
        uint8_t buf[SEG_CONFIG_FRAME_SIZE];
        size_t m = seg_encode_config(buf, sizeof buf, node->segment_id, msg.hdr.seq, now_ns(), &out);
        if (m) uart_write(u, buf, m);
        return 0;
    }
    if (seg_rx_feed(&node->rx_setpoint, frame, n, &msg) != SEG_OK) return 1;
    seg_offer_setpoint(&node->ctrl, msg.body.setpoint.value, msg.body.setpoint.u_ff, msg.hdr.seq);
    return 0;
}

static int parse(const char *text, double *out) {
    char *end = NULL;
    errno = 0;
    *out = strtod(text, &end);
    return errno == 0 && end != text && *end == '\0' && isfinite(*out);
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: seg_sil DEVICE key=value ...\n");
        return 2;
    }
    /* defaults: the paper's reference model and limits, one 1 ms tick, 100 ms watchdog, a plant at rest */
    double v_segment = 0, v_horizon = 0, v_a1m = 4000, v_a2m = 460, v_bm = 100, v_hold = 0.05, v_uc = 30,
           v_gamma = 0, v_theta0 = 1, v_tmin = 0, v_tmax = 10, v_center = 50, v_dmin = 20, v_dmax = 80, v_dt = 0.001,
           v_watchdog = 100, v_every = 10, v_duration = 0, v_delay = 0, v_gp = 1, v_gn = 1, v_bias = 0,
           v_mlimit = 1e9, v_gbias = 0, v_glyap = 0, v_norm = 0, v_sigma = 0, v_split = 0, v_blimit = 6;
    double phi[4] = {1, 0, 0, 1}, gam[2] = {0, 0};
    struct { const char *key; double *value; } keys[] = {
        {"segment", &v_segment}, {"horizon", &v_horizon}, {"a1m", &v_a1m}, {"a2m", &v_a2m}, {"bm", &v_bm},
        {"hold_s", &v_hold}, {"uc_limit", &v_uc}, {"gamma", &v_gamma}, {"theta_init", &v_theta0},
        {"theta_min", &v_tmin}, {"theta_max", &v_tmax}, {"duty_center", &v_center}, {"duty_min", &v_dmin},
        {"duty_max", &v_dmax}, {"dt", &v_dt}, {"watchdog_ticks", &v_watchdog}, {"telemetry_every", &v_every},
        {"duration_s", &v_duration}, {"delay_ticks", &v_delay}, {"gain_pos", &v_gp}, {"gain_neg", &v_gn},
        {"bias", &v_bias}, {"moment_limit", &v_mlimit}, {"phi0", &phi[0]}, {"phi1", &phi[1]}, {"phi2", &phi[2]},
        {"phi3", &phi[3]}, {"gam0", &gam[0]}, {"gam1", &gam[1]}, {"gamma_bias", &v_gbias},
        {"gamma_lyapunov", &v_glyap}, {"normalization", &v_norm}, {"sigma", &v_sigma}, {"split", &v_split},
        {"bias_limit", &v_blimit},
    };
    for (int i = 2; i < argc; i++) {
        const char *eq = strchr(argv[i], '=');
        size_t k, nkeys = sizeof keys / sizeof keys[0];
        for (k = 0; eq && k < nkeys; k++)
            if (strlen(keys[k].key) == (size_t)(eq - argv[i]) && strncmp(keys[k].key, argv[i], (size_t)(eq - argv[i])) == 0)
                break;
        if (!eq || k == nkeys || !parse(eq + 1, keys[k].value)) {
            fprintf(stderr, "seg_sil: bad argument %s\n", argv[i]);
            return 2;
        }
    }
    if (v_every < 1 || v_every > MAX_BATCH || v_delay < 0 || v_delay >= DELAY_LEN || v_segment < 0 || v_segment > 65535) {
        fprintf(stderr, "seg_sil: telemetry_every must be 1..%u, delay_ticks 0..%u, segment 0..65535\n", MAX_BATCH,
                DELAY_LEN - 1u);
        return 2;
    }
    seg_params_t params = {(float)v_a1m, (float)v_a2m, (float)v_bm, (float)v_hold, (float)v_uc, (float)v_gamma,
                           (float)v_theta0, (float)v_tmin, (float)v_tmax, (float)v_center, (float)v_dmin,
                           (float)v_dmax, (float)v_dt, (uint32_t)v_horizon, (uint32_t)v_watchdog,
                           (float)v_gbias, (float)v_glyap, (float)v_norm, (float)v_sigma, (float)v_split,
                           (float)v_blimit};  /* the law's gains; by default the MIT rule's, segment.law_gains("mit") */
    node_t node;
    memset(&node, 0, sizeof node);
    node.segment_id = (uint16_t)v_segment;
    int err = seg_init(&node.ctrl, &params);
    if (err != SEG_CTRL_OK) {
        fprintf(stderr, "seg_sil: parameters refused: %s\n", seg_strerror(err));
        return 2;
    }
    seg_rx_init(&node.rx_setpoint, SEG_SETPOINT, node.segment_id, params.horizon_ticks ? SEG_MODE_XD : SEG_MODE_UC, 1);
    plant_t plant;
    memset(&plant, 0, sizeof plant);
    memcpy(plant.phi, phi, sizeof phi);
    memcpy(plant.gam, gam, sizeof gam);
    plant.gain_pos = v_gp; plant.gain_neg = v_gn; plant.bias = v_bias; plant.moment_limit = v_mlimit;
    plant.delay = (unsigned)v_delay;
    for (unsigned i = 0; i < DELAY_LEN; i++) plant.line[i] = 50.0f;

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    uart_t uart = {-1, argv[1], 0, 0, 0};
    if (strncmp(argv[1], "fd:", 3) == 0) {
        double fd_number = -1;
        if (!parse(argv[1] + 3, &fd_number) || fd_number < 0) {
            fprintf(stderr, "seg_sil: bad descriptor %s\n", argv[1]);
            return 2;
        }
        uart.fd = (int)fd_number;
        uart.path = NULL;
        fcntl(uart.fd, F_SETFL, fcntl(uart.fd, F_GETFL) | O_NONBLOCK);
    } else {
        uart.fd = open_line(argv[1]);
    }
    uint8_t rxbuf[SEG_COBS_MAX_ENCODED(256u)];
    seg_splitter_t splitter;
    seg_splitter_init(&splitter, rxbuf, sizeof rxbuf);
    seg_sample_t batch[MAX_BATCH];
    uint32_t in_batch = 0, batch_first = 0, batch_flags = 0, missed = 0;
    uint64_t period = (uint64_t)(v_dt * 1e9 + 0.5), start = now_ns();
    uint64_t end_tick = v_duration > 0 ? (uint64_t)(v_duration / v_dt + 0.5) : UINT64_MAX;
    fprintf(stderr, "seg_sil: segment %u on %s, %s mode, telemetry every %u ticks\n", (unsigned)node.segment_id,
            argv[1], params.horizon_ticks ? "x_d" : "u_c", (unsigned)v_every);

    for (uint64_t n = 0; n < end_tick && !stop_requested; n++) {
        uint64_t deadline = start + n * period;
        struct timespec ts = {(time_t)(deadline / 1000000000u), (long)(deadline % 1000000000u)};
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        if (now_ns() > deadline + period) missed++;
        if (uart.fd < 0 && uart.path && now_ns() >= uart.reopen_at) {
            uart.fd = open_line(uart.path);
            if (uart.fd >= 0) uart.reopened++;
            else uart.reopen_at = now_ns() + 100000000u;
        }
        if (uart.fd >= 0) {
            uint8_t chunk[512];
            ssize_t got = read(uart.fd, chunk, sizeof chunk);
            if (got > 0) {
                size_t off = 0;
                while (off < (size_t)got) {
                    const uint8_t *frame = NULL;
                    size_t len = 0;
                    off += seg_splitter_feed(&splitter, chunk + off, (size_t)got - off, &frame, &len);
                    if (frame) {
                        uint8_t decoded[256];
                        size_t dlen = 0;
                        if (seg_cobs_decode(frame, len, decoded, sizeof decoded, &dlen) != SEG_COBS_OK ||
                            handle_frame(&node, &uart, decoded, dlen))
                            batch_flags |= SEG_FLAG_SETPOINT_REJECTED;
                    }
                }
            } else if (uart.path && (got == 0 || (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR))) {
                close(uart.fd);  /* hung up: the cable is out; try again in 100 ms */
                uart.fd = -1;
                uart.reopen_at = now_ns() + 100000000u;
            }  /* an inherited pty master reads EIO while no one holds the other end: wait for it */
        }
        seg_output_t out = seg_update(&node.ctrl, (float)plant.x);
        if (out.flags & SEG_OUT_TRIPPED) seg_rx_resync(&node.rx_setpoint);
        plant_step(&plant, out.duty, out.tick);
        if (in_batch == 0) batch_first = out.tick;
        batch[in_batch++] = (seg_sample_t){out.x, out.x_m, out.v_m, out.theta, out.u_c, out.duty};
        if (out.flags & SEG_OUT_TRIPPED) batch_flags |= SEG_FLAG_WATCHDOG_TRIPPED;
        if (out.flags & SEG_OUT_SENSOR_FAULT) batch_flags |= SEG_FLAG_SENSOR_FAULT;
        if (in_batch == (uint32_t)v_every) {
            if (out.flags & SEG_OUT_SAFE) batch_flags |= SEG_FLAG_SAFE;
            seg_telemetry_t t = {batch_first, (uint16_t)in_batch, (uint16_t)batch_flags, node.ctrl.last_seq,
                                 node.ctrl.applied_tick};
            uint8_t frame[SEG_TELEMETRY_FRAME_SIZE(MAX_BATCH)];
            size_t m = seg_encode_telemetry(frame, sizeof frame, node.segment_id, ++node.telemetry_seq, now_ns(), &t,
                                            batch);
            if (m) uart_write(&uart, frame, m);
            in_batch = 0;
            batch_flags = 0;
        }
    }
    uint32_t rejected = 0;
    for (unsigned r = 0; r < SEG_N_REASONS; r++) rejected += node.rx_setpoint.counters.rejected[r];
    fprintf(stderr, "seg_sil: stopped after %u ticks: %u missed, %u watchdog trips, %u setpoints applied, "
                    "%u rejected, %u bytes dropped, line reopened %u times\n",
            (unsigned)node.ctrl.tick, (unsigned)missed, (unsigned)node.ctrl.trips, (unsigned)node.ctrl.applied,
            (unsigned)rejected, (unsigned)uart.dropped_bytes, (unsigned)uart.reopened);
    if (uart.fd >= 0) close(uart.fd);
    return 0;
}
