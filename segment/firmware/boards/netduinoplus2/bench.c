/*
 * bench.c - the cost of a tick on the board, in instructions counted by QEMU.
 *
 * Run under `qemu-system-arm -M netduinoplus2 -icount shift=0,align=off,sleep=off`: the virtual
 * clock then advances 1 ns per guest instruction, and TIM2, which QEMU's STM32F405 model clocks
 * at 1 GHz, counts exactly one per executed instruction (on hardware, read DWT_CYCCNT instead:
 * docs/firmware.md). The board's own code runs: board_tick (the SysTick body: the receive ring
 * through seg_app_receive, seg_app_tick with telemetry and diagnostics), with received frames
 * injected into the receive ring as the USART interrupt would. The sensor and valve hooks are a
 * load and a store, as an ADC result and a PWM compare register would be; the plant stand-in
 * steps outside the counted span so the loop is still closed.
 *
 * Scenarios, one output line each: `name mean max ticks` [instructions], measurement overhead
 * subtracted:
 *   core_xd        seg_update alone, x_d mode, the host callgrind driver's loop (comparable to it)
 *   core_uc        seg_update alone, u_c mode
 *   tick_uc        board_tick, u_c mode, a setpoint frame every 10 ticks, telemetry every 10
 *   tick_xd        the same in x_d mode
 *   worst_read_*   every tick receives a setpoint and a config read; max is a batch tick's
 *   worst_write_*  every tick receives a setpoint and a config write (answered)
 *   diagnostics    the tick that also sends the diagnostics frame (n mod 1000 = 500), with both frames
 *   rx_budget      a tick that takes BOARD_RX_PER_TICK bytes of setpoint frames (the receive cap)
 *   rx_byte        the receive interrupt's work per byte (board_rx_push)
 *
 * With the word `trace` on the command line it runs only TRACE_TICKS ticks of the worst_write_xd
 * scenario, each board_tick between calls of bench_mark_begin and bench_mark_end, for a cycle
 * model of the executed instructions (segment.firmware.tick_cycles: QEMU -d exec,in_asm).
 *
 * With `feed=PATH segment=N` it is the board's receive path without the USART register: the
 * bytes of a host file go through board_rx_push as the receive interrupt would take them, the
 * tick draining the queue whenever it is full (segment N, u_c mode, waiting), then it prints the
 * diagnostics counters and the state (segment.firmware.feed_frames).
 */
#include "board.h"
#include "semihost.h"
#include "stm32f4.h"

static volatile float sensor_x;
static volatile float valve_duty;

float seg_board_read_angle(void)
{
    return sensor_x;
}

void seg_board_write_duty(float duty)
{
    valve_duty = duty;
}

seg_plant_t board_plant;

static uint32_t overhead;
static int tracing;

#define TRACE_TICKS 20u

/* Markers for the trace (never inlined, so each is a block of its own at its own address). */
__attribute__((noinline)) void bench_mark_begin(void);
__attribute__((noinline)) void bench_mark_end(void);

void bench_mark_begin(void)
{
    __asm__ __volatile__("" ::: "memory");
}

void bench_mark_end(void)
{
    __asm__ __volatile__("" ::: "memory");
}

static uint32_t counter(void)
{
    return TIM2_CNT;
}

typedef struct {
    const char *name;
    uint64_t sum;
    uint32_t max, n;
} stat_t;

static void add(stat_t *s, uint32_t t0, uint32_t t1)
{
    const uint32_t d = t1 - t0 - overhead;
    s->sum += d;
    s->max = d > s->max ? d : s->max;
    s->n += 1u;
}

/* One output line: `label v0 v1 ...`. */
static void write_line(const char *label, const uint32_t *v, uint32_t n)
{
    uint32_t i;
    sh_write0(label);
    for (i = 0u; i < n; ++i) {
        sh_write0(" ");
        sh_write_u32(v[i]);
    }
    sh_write0("\n");
}

static void report(const stat_t *s)
{
    const uint32_t whole = (uint32_t)(s->sum / s->n), tenths = (uint32_t)((s->sum * 10u / s->n) % 10u);
    sh_write0(s->name);
    sh_write0(" ");
    sh_write_u32(whole);
    sh_write0(".");
    sh_write_u32(tenths);
    sh_write0(" ");
    sh_write_u32(s->max);
    sh_write0(" ");
    sh_write_u32(s->n);
    sh_write0("\n");
}

static seg_params_t paper(uint32_t horizon)
{
    /* a1m a2m bm hold_s uc_limit gamma theta_init theta_min theta_max duty_center duty_min duty_max dt_s,
     * horizon watchdog, the law family's gains (the MIT rule) */
    seg_params_t p = {4000.f, 460.f, 100.f, 0.05f, 30.f, 65.6f, 1.f, 0.f, 10.f, 50.f, 20.f, 80.f, 0.001f, 0u, 100u,
                      0.f, 0.f, 0.f, 0.f, 0.f, 6.f};
    p.horizon_ticks = horizon;
    return p;
}

/* The callgrind driver of tentacle/bench/_firmware.py, on the board. */
static void core(stat_t *s, uint32_t horizon, uint32_t ticks)
{
    static seg_ctrl_t c;
    const seg_params_t p = paper(horizon);
    float acc = 0.0f, x = 0.0f;
    uint32_t n;
    (void)seg_init(&c, &p);
    for (n = 0u; n < ticks; ++n) {
        seg_output_t o;
        uint32_t t0, t1;
        if (n % 10u == 0u) {
            (void)seg_offer_setpoint(&c, horizon ? 0.3f : 10.0f, 0.0f, n);
        }
        t0 = counter();
        o = seg_update(&c, x);
        t1 = counter();
        add(s, t0, t1);
        x += 0.001f * (o.duty - 50.0f) * 0.01f;
        acc += o.duty;
    }
    sensor_x = acc; /* keep the results alive */
}

/* COBS-framed bytes into the receive ring, as the USART interrupt would put them. */
static void inject(const uint8_t *frame, size_t n)
{
    uint8_t enc[SEG_COBS_MAX_ENCODED(SEG_CONFIG_FRAME_SIZE) + 2u];
    const size_t m = seg_cobs_encode(frame, n, enc + 1, sizeof enc - 2u);
    size_t i;
    enc[0] = 0u;
    enc[m + 1u] = 0u;
    for (i = 0u; i < m + 2u; ++i) {
        (void)board_rx_push(enc[i]);
    }
}

static void inject_setpoint(uint32_t horizon, uint32_t seq)
{
    uint8_t buf[SEG_SETPOINT_FRAME_SIZE];
    seg_setpoint_t sp;
    sp.mode = horizon ? SEG_MODE_XD : SEG_MODE_UC;
    sp.horizon = 10u;
    sp.value = horizon ? 0.3f : 10.0f;
    sp.u_ff = 2.0f; /* the second channel carries something, as a two-channel coordinator sends */
    inject(buf, seg_encode_setpoint(buf, sizeof buf, 0u, seq, (uint64_t)seq * 10000000u, &sp));
}

static void inject_config(uint8_t op)
{
    uint8_t buf[SEG_CONFIG_FRAME_SIZE];
    const seg_params_t *p = &board_app.ctrl.params;
    seg_config_t c;
    c.op = op;
    c.watchdog_ms = op == SEG_CONFIG_WRITE ? 100u : 0u;
    c.gamma = op == SEG_CONFIG_WRITE ? p->gamma : 0.0f;
    c.a1m = op == SEG_CONFIG_WRITE ? p->a1m : 0.0f;
    c.a2m = op == SEG_CONFIG_WRITE ? p->a2m : 0.0f;
    c.bm = op == SEG_CONFIG_WRITE ? p->bm : 0.0f;
    c.hold_s = op == SEG_CONFIG_WRITE ? p->hold_s : 0.0f;
    c.uc_limit = op == SEG_CONFIG_WRITE ? p->uc_limit : 0.0f;
    c.duty_min = op == SEG_CONFIG_WRITE ? p->duty_min : 0.0f;
    c.duty_max = op == SEG_CONFIG_WRITE ? p->duty_max : 0.0f;
    c.theta_min = op == SEG_CONFIG_WRITE ? p->theta_min : 0.0f;
    c.theta_max = op == SEG_CONFIG_WRITE ? p->theta_max : 0.0f;
    c.gamma_bias = op == SEG_CONFIG_WRITE ? p->gamma_bias : 0.0f;
    c.gamma_lyapunov = op == SEG_CONFIG_WRITE ? p->gamma_lyapunov : 0.0f;
    c.normalization = op == SEG_CONFIG_WRITE ? p->normalization : 0.0f;
    c.sigma = op == SEG_CONFIG_WRITE ? p->sigma : 0.0f;
    c.split = op == SEG_CONFIG_WRITE ? p->split : 0.0f;
    c.bias_limit = op == SEG_CONFIG_WRITE ? p->bias_limit : 0.0f;
    inject(buf, seg_encode_config(buf, sizeof buf, 0u, 0u, 0u, &c));
}

/* kind: 0 a setpoint every 10 ticks; 1 a setpoint and a config read every tick; 2 with a write;
 * 3 setpoint frames up to the receive cap every tick. Batch ticks and the diagnostics tick go to
 * `batch` and `diag` when given. */
static void ticks(stat_t *all, stat_t *batch, stat_t *diag, uint32_t horizon, int kind, uint32_t count)
{
    const seg_params_t p = paper(horizon);
    uint32_t n, seq = 1u;
    seg_plant_init(&board_plant);
    board_plant.phi[0] = 1.0;
    board_plant.phi[1] = 0.001;
    board_plant.phi[2] = -0.6;
    board_plant.phi[3] = 0.95;
    board_plant.gam[0] = 1e-6;
    board_plant.gam[1] = 1e-3;
    board_plant.gain_pos = 1.0;
    board_plant.gain_neg = 1.0;
    board_plant.moment_limit = 1e9;
    (void)seg_app_init(&board_app, &p, 0u, 10u);
    for (n = 0u; n < count; ++n) {
        uint32_t t0, t1;
        const uint32_t tick = board_app.ctrl.tick;
        if (kind == 3) {
            uint32_t bytes;
            const uint32_t step = SEG_SETPOINT_FRAME_SIZE + 2u; /* a frame and its delimiters */
            for (bytes = 0u; bytes + step <= BOARD_RX_PER_TICK; bytes += step) {
                inject_setpoint(horizon, seq++);
            }
        } else if (kind > 0 || n % 10u == 0u) {
            inject_setpoint(horizon, seq++);
        }
        if (kind == 1 || kind == 2) {
            inject_config(kind == 1 ? SEG_CONFIG_READ : SEG_CONFIG_WRITE);
        }
        sensor_x = seg_plant_angle(&board_plant);
        if (tracing) {
            bench_mark_begin();
        }
        t0 = counter();
        board_tick();
        t1 = counter();
        if (tracing) {
            bench_mark_end();
        }
        seg_plant_step(&board_plant, valve_duty);
        board_tx_poll(); /* to the UART (QEMU: -serial null), outside the counted span */
        add(all, t0, t1);
        if (batch != NULL && tick % 10u == 9u) {
            add(batch, t0, t1);
        }
        if (diag != NULL && tick % SEG_APP_DIAGNOSTICS_EVERY == SEG_APP_DIAGNOSTICS_PHASE) {
            add(diag, t0, t1);
        }
    }
}

/* The decimal value of the word `key`N, or `otherwise`. */
static uint32_t number(const char *line, int len, const char *key, uint32_t otherwise)
{
    int i;
    for (i = 0; i < len; ++i) {
        int k = 0;
        while (key[k] != '\0' && i + k < len && line[i + k] == key[k]) {
            ++k;
        }
        if (key[k] == '\0' && (i == 0 || line[i - 1] == ' ')) {
            uint32_t v = 0u;
            for (i += k; i < len && line[i] >= '0' && line[i] <= '9'; ++i) {
                v = 10u * v + (uint32_t)(line[i] - '0');
            }
            return v;
        }
    }
    return otherwise;
}

static int feed(char *line, int len)
{
    static uint8_t chunk[1024];
    const seg_params_t p = paper(0u);
    uint32_t counters[SEG_APP_N_COUNTERS], state[5], i;
    const uint16_t id = (uint16_t)number(line, len, "segment=", 0u);
    char *path = NULL;
    int fd, n, k;
    for (k = 0; k + 5 < len; ++k) {
        if (line[k] == ' ' && line[k + 1] == 'f' && line[k + 2] == 'e' && line[k + 3] == 'e' && line[k + 4] == 'd' &&
            line[k + 5] == '=') {
            path = line + k + 6;
        }
    }
    for (k = 0; k < len; ++k) {
        line[k] = line[k] == ' ' ? '\0' : line[k];
    }
    fd = path != NULL ? sh_open(path, 1) : -1;
    if (fd < 0 || seg_app_init(&board_app, &p, id, 10u) != SEG_CTRL_OK) {
        sh_write0("seg_bench: cannot feed\n");
        return 1;
    }
    seg_plant_init(&board_plant);
    while ((n = sh_read(fd, chunk, sizeof chunk)) > 0) {
        for (k = 0; k < n; ++k) {
            while (!board_rx_room()) {
                board_tick();
                board_tx_poll();
            }
            (void)board_rx_push(chunk[k]);
        }
    }
    sh_close(fd);
    for (i = 0u; i < BOARD_RX_FRAMES + 2u; ++i) {
        board_tick();
        board_tx_poll();
    }
    seg_app_counters(&board_app, counters);
    write_line("counters", counters, SEG_APP_N_COUNTERS);
    state[0] = board_app.ctrl.applied;
    state[1] = board_app.ctrl.ever_set;
    state[2] = board_app.ctrl.trips;
    state[3] = board_app.config_refused;
    state[4] = board_app.reply_count + board_app.replies_dropped;
    write_line("state", state, 5u);
    return 0;
}

int main(void)
{
    stat_t core_xd = {"core_xd", 0u, 0u, 0u}, core_uc = {"core_uc", 0u, 0u, 0u};
    stat_t tick_uc = {"tick_uc", 0u, 0u, 0u}, tick_xd = {"tick_xd", 0u, 0u, 0u};
    stat_t wr_uc = {"worst_read_uc", 0u, 0u, 0u}, wr_xd = {"worst_read_xd", 0u, 0u, 0u};
    stat_t ww_uc = {"worst_write_uc", 0u, 0u, 0u}, ww_xd = {"worst_write_xd", 0u, 0u, 0u};
    stat_t batch_uc = {"batch_tick_uc", 0u, 0u, 0u}, batch_xd = {"batch_tick_xd", 0u, 0u, 0u};
    stat_t diag = {"diagnostics", 0u, 0u, 0u}, flood = {"rx_budget", 0u, 0u, 0u}, rx = {"rx_byte", 0u, 0u, 0u};
    static char line[256];
    int len = sh_cmdline(line, sizeof line);
    uint32_t t0, t1, i, totals[3];
    for (i = 0u; len > 6 && i + 6u <= (uint32_t)len; ++i) { /* the word " trace" after the image's path */
        tracing |= line[i] == ' ' && line[i + 1u] == 't' && line[i + 2u] == 'r' && line[i + 3u] == 'a' &&
                   line[i + 4u] == 'c' && line[i + 5u] == 'e';
    }
    if (len > 0 && number(line, len, "segment=", 65536u) != 65536u) {
        return feed(line, len);
    }
    RCC_APB1ENR |= RCC_APB1ENR_TIM2EN;
    TIM2_PSC = 0u;
    TIM2_ARR = 0xFFFFFFFFu;
    TIM2_EGR = 1u;
    TIM2_CR1 = 1u;
    t0 = counter();
    t1 = counter();
    overhead = t1 - t0;
    if (tracing) {
        ticks(&ww_xd, NULL, NULL, 10u, 2, TRACE_TICKS);
        report(&ww_xd);
        return 0;
    }
    core(&core_xd, 10u, 5000u);
    core(&core_uc, 0u, 5000u);
    ticks(&tick_uc, NULL, NULL, 0u, 0, 2000u);
    ticks(&tick_xd, NULL, NULL, 10u, 0, 2000u);
    ticks(&wr_uc, &batch_uc, NULL, 0u, 1, 1000u);
    ticks(&wr_xd, &batch_xd, NULL, 10u, 1, 1000u);
    ticks(&ww_uc, NULL, &diag, 0u, 2, 1000u);
    ticks(&ww_xd, NULL, &diag, 10u, 2, 1000u);
    ticks(&flood, NULL, NULL, 10u, 3, 200u);
    for (i = 0u; i < 512u; ++i) {
        t0 = counter();
        (void)board_rx_push((uint8_t)i);
        t1 = counter();
        add(&rx, t0, t1);
        if (i % 64u == 63u) {
            board_tick(); /* drain */
        }
    }
    write_line("overhead", &overhead, 1u);
    report(&core_xd);
    report(&core_uc);
    report(&tick_uc);
    report(&tick_xd);
    report(&wr_uc);
    report(&wr_xd);
    report(&batch_uc);
    report(&batch_xd);
    report(&ww_uc);
    report(&ww_xd);
    report(&diag);
    report(&flood);
    report(&rx);
    totals[0] = board_app.ctrl.applied;
    totals[1] = board_app.config_refused;
    totals[2] = board_app.uart_dropped + board_app.tx_dropped;
    write_line("applied_refused_dropped", totals, 3u);
    return 0;
}
