/*
 * board.c - the netduinoplus2 board (STM32F405RG, Cortex-M4F, 168 MHz) for the segment
 * firmware: USART1 with a receive interrupt and a transmit ring drained by the main loop, the
 * 1 kHz SysTick interrupt that runs one tick, the clock and UART hooks of seg_board.h, and the
 * provisioning of the settings from the semihosting command line. See board.h.
 *
 * Priorities: the USART1 receive interrupt (0x40) preempts the tick (SysTick, 0x80). The
 * interrupt splits the byte stream at the COBS delimiters (board_app.splitter is its own) and
 * queues whole frames; the tick takes up to BOARD_RX_PER_TICK bytes of frames from the queue (one
 * producer, one consumer) into seg_app_receive_frame. Apart from the splitter the tick is the
 * only context that touches board_app, so seg_offer_setpoint and seg_update never run concurrently.
 *
 * Flow control: when the queue is full the interrupt masks itself, and the next byte waits in the
 * data register until the tick has taken frames from the queue and unmasks it. Under QEMU the line
 * then waits (nothing is lost); on hardware a sender faster than BOARD_RX_PER_TICK bytes per ms
 * overruns the USART, and each overrun counts in the diagnostics (seg_app_t.uart_dropped).
 */
#include "board.h"

#include <string.h>

#include "semihost.h"
#include "stm32f4.h"

seg_app_t board_app;

static uint8_t rx_frames[BOARD_RX_FRAMES][SEG_COBS_MAX_ENCODED(SEG_APP_RX_FRAME)];
static uint16_t rx_lengths[BOARD_RX_FRAMES];
static volatile uint32_t rx_head, rx_tail; /* frames; head: the interrupt's, tail: the tick's */
static volatile uint32_t rx_dropped;       /* overruns, frames without room (the interrupt's) */
static uint8_t tx_ring[BOARD_TX_RING];
static volatile uint32_t tx_head, tx_tail; /* head: the tick's, tail: the main loop's */
static uint32_t tx_dropped;                /* bytes of frames that did not fit (the tick's) */
static volatile uint32_t board_ms;         /* ticks started, the clock of the stamps */
static uint64_t board_clock0_ns;           /* the stamps' origin: the host's clock at boot [ns] */

/* -- hooks: the UART and the clock -- */

void seg_board_uart_send(const uint8_t *data, size_t n)
{
    const uint32_t head = tx_head, used = (head + BOARD_TX_RING - tx_tail) % BOARD_TX_RING;
    const size_t first = n < (size_t)(BOARD_TX_RING - head) ? n : (size_t)(BOARD_TX_RING - head);
    if (n > (size_t)(BOARD_TX_RING - 1u - used)) {
        tx_dropped += (uint32_t)n; /* a whole frame or none of it */
        return;
    }
    memcpy(tx_ring + head, data, first);
    memcpy(tx_ring, data + first, n - first);
    tx_head = (uint32_t)((head + n) % BOARD_TX_RING);
}

uint64_t seg_board_now_ns(void)
{
    return board_clock0_ns + (uint64_t)board_ms * 1000000u;
}

/* -- the UART -- */

int board_rx_push(uint8_t byte)
{
    seg_splitter_t *sp = &board_app.splitter;
    const uint32_t head = rx_head;
    if (!seg_splitter_push(sp, byte)) {
        return 0;
    }
    if ((head + 1u) % BOARD_RX_FRAMES == rx_tail) {
        rx_dropped += 1u; /* no room (the interrupt masks itself before this can happen) */
        return 0;
    }
    memcpy(rx_frames[head], sp->buf, sp->len); /* the splitter reuses its buffer from the next byte */
    rx_lengths[head] = (uint16_t)sp->len;
    rx_head = (head + 1u) % BOARD_RX_FRAMES;
    if ((rx_head + 1u) % BOARD_RX_FRAMES == rx_tail) {
        USART1_CR1 &= ~USART_CR1_RXNEIE; /* full: the next byte waits in DR until the tick unmasks */
    }
    return 1;
}

int board_rx_room(void)
{
    return (rx_head + 1u) % BOARD_RX_FRAMES != rx_tail;
}

/*
 * Under QEMU every read of USART1_SR or _DR wakes the emulator's I/O thread (it offers the next
 * received byte), so the QEMU build reads DR once per interrupt and never polls SR for TXE: the
 * model transmits synchronously, TXE is always set. Hardware (BOARD_QEMU 0) reads SR for the
 * overrun flag and waits for TXE.
 */
void USART1_IRQHandler(void)
{
#if !BOARD_QEMU
    if (USART1_SR & USART_SR_ORE) {
        rx_dropped += 1u; /* the DR read below clears it */
    }
#endif
    (void)board_rx_push((uint8_t)(USART1_DR & 0xFFu)); /* reading DR clears RXNE */
#if BOARD_QEMU
    (void)USART1_SR; /* a second wake-up of QEMU's I/O thread: it then polls the line again at once */
#endif
}

void board_tx_poll(void)
{
    uint32_t tail = tx_tail;
    while (tail != tx_head) {
#if !BOARD_QEMU
        while (!(USART1_SR & USART_SR_TXE)) {
        }
#endif
        USART1_DR = tx_ring[tail];
        tail = (tail + 1u) % BOARD_TX_RING;
        tx_tail = tail;
    }
}

static void uart_init(void)
{
    RCC_AHB1ENR |= RCC_AHB1ENR_GPIOAEN;
    RCC_APB2ENR |= RCC_APB2ENR_USART1EN;
    GPIOA_MODER = (GPIOA_MODER & ~(0xFu << 18)) | (0xAu << 18);  /* PA9, PA10: alternate function */
    GPIOA_AFRH = (GPIOA_AFRH & ~(0xFFu << 4)) | (0x77u << 4);    /* AF7: USART1 */
    USART1_BRR = 0x54u; /* 84 MHz / (16 x 5.25) = 1 Mbaud */
    USART1_CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    NVIC_IPR_BYTE(USART1_IRQN) = 0x40u;
    NVIC_ISER(USART1_IRQN / 32u) = 1u << (USART1_IRQN % 32u);
}

/* -- the tick -- */

void board_tick(void)
{
    uint32_t taken = 0u;
    board_ms += 1u;
    while (rx_tail != rx_head && (taken == 0u || taken + rx_lengths[rx_tail] <= BOARD_RX_PER_TICK)) {
        const uint32_t tail = rx_tail;
        seg_app_receive_frame(&board_app, rx_frames[tail], rx_lengths[tail]);
        taken += rx_lengths[tail];
        rx_tail = (tail + 1u) % BOARD_RX_FRAMES;
    }
    if (!(USART1_CR1 & USART_CR1_RXNEIE) && (rx_head + 1u) % BOARD_RX_FRAMES != rx_tail) {
        USART1_CR1 |= USART_CR1_RXNEIE; /* room again: take the byte that waits */
    }
    board_app.uart_dropped = rx_dropped + tx_dropped;
    (void)seg_app_tick(&board_app);
}

/*
 * The tick interrupt runs the ticks that are due by the millisecond clock (TIM2): one, or more
 * when interrupts were lost. Under QEMU the virtual clock follows the host's, and a host that
 * deschedules the emulator for over a millisecond merges SysTick interrupts; the board then
 * catches up as host/seg_sil.c does (late ticks count as missed), so its tick count stays the
 * emulated time in ms. On hardware only a tick that overruns its millisecond makes one late.
 */
static uint32_t clock_last_us, clock_rest_us, clock_ms;

void SysTick_Handler(void)
{
    const uint32_t now_us = TIM2_CNT, delta_us = now_us - clock_last_us; /* wraps after 71 min: fine */
    uint32_t runs = 0u, due;
    clock_last_us = now_us;
    clock_ms += (clock_rest_us + delta_us) / 1000u;
    clock_rest_us = (clock_rest_us + delta_us) % 1000u;
    due = clock_ms; /* whole milliseconds since board_run started the clocks */
    do {
        board_tick();
        runs += 1u;
    } while ((int32_t)(due - board_ms) > 0 && runs < BOARD_MAX_CATCH_UP);
    board_app.missed_ticks += runs - 1u;
#if BOARD_QEMU
    /* QEMU's USART transmits at once, and an emulator that caught up runs SysTick handlers back to
     * back, the main loop starved: the frames of those ticks would fill the ring and be dropped.
     * So the QEMU build drains the line here (and only here); hardware drains it from the main loop. */
    board_tx_poll();
#endif
}

void board_run(void)
{
    uart_init();
    SCB_SHPR3 = (SCB_SHPR3 & 0x00FFFFFFu) | (0x80u << 24);
    RCC_APB1ENR |= RCC_APB1ENR_TIM2EN; /* the clock: TIM2 counts microseconds (PSC is 16 bits) */
    TIM2_PSC = BOARD_TIM2_HZ / 1000000u - 1u;
    TIM2_ARR = 0xFFFFFFFFu;
    TIM2_EGR = 1u; /* load the prescaler, counter to 0 */
    TIM2_CR1 = 1u;
    SYST_RVR = STM_SYSCLK_HZ / 1000u - 1u;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
    for (;;) {
#if !BOARD_QEMU
        board_tx_poll();
#endif
        __asm__ __volatile__("cpsid i" ::: "memory");
        if (tx_tail == tx_head) {
            __asm__ __volatile__("wfi"); /* a pending interrupt wakes it even while masked */
        }
        __asm__ __volatile__("cpsie i" ::: "memory");
    }
}

/* -- provisioning: key=0x<bits of a double> words on the semihosting command line -- */

typedef union {
    uint64_t u;
    double d;
} double_bits;

static int parse_hex(const char *s, size_t n, double *out)
{
    double_bits b;
    size_t i;
    b.u = 0u;
    if (n != 18u || s[0] != '0' || (s[1] != 'x' && s[1] != 'X')) {
        return 0;
    }
    for (i = 2u; i < n; ++i) {
        const char c = s[i];
        const uint64_t digit = c >= '0' && c <= '9' ? (uint64_t)(c - '0')
                               : c >= 'a' && c <= 'f' ? (uint64_t)(c - 'a' + 10)
                               : c >= 'A' && c <= 'F' ? (uint64_t)(c - 'A' + 10) : 16u;
        if (digit > 15u) {
            return 0;
        }
        b.u = (b.u << 4) | digit;
    }
    *out = b.d;
    return 1;
}

static int same(const char *key, const char *word, size_t n)
{
    size_t i;
    for (i = 0u; i < n; ++i) {
        if (key[i] != word[i]) {
            return 0;
        }
    }
    return key[n] == '\0';
}

static int refuse(const char *why, const char *word, size_t n)
{
    char shown[48];
    size_t i;
    for (i = 0u; i < n && i + 1u < sizeof shown; ++i) {
        shown[i] = word[i];
    }
    shown[i] = '\0';
    sh_write0("seg_board: ");
    sh_write0(why);
    sh_write0(shown);
    sh_write0("\n");
    return -1;
}

static int finite_in(double v, double lo, double hi)
{
    return v >= lo && v <= hi; /* false for NaN */
}

int board_init(void)
{
    static char line[2048];
    /* defaults: host/seg_sil.c's (the paper's reference model and limits, 1 ms, 100 ms watchdog) */
    double v_segment = 0, v_horizon = 0, v_a1m = 4000, v_a2m = 460, v_bm = 100, v_hold = 0.05, v_uc = 30,
           v_gamma = 0, v_theta0 = 1, v_tmin = 0, v_tmax = 10, v_center = 50, v_dmin = 20, v_dmax = 80,
           v_dt = 0.001, v_watchdog = 100, v_every = 10, v_delay = 0, v_gp = 1, v_gn = 1, v_bias = 0,
           v_mlimit = 1e9, v_clock = 0, v_gbias = 0, v_glyap = 0, v_norm = 0, v_sigma = 0, v_split = 0,
           v_blimit = 6;
    double phi[4] = {1, 0, 0, 1}, gam[2] = {0, 0};
    struct {
        const char *key;
        double *value;
    } keys[] = {
        {"segment", &v_segment}, {"horizon", &v_horizon}, {"a1m", &v_a1m}, {"a2m", &v_a2m}, {"bm", &v_bm},
        {"hold_s", &v_hold}, {"uc_limit", &v_uc}, {"gamma", &v_gamma}, {"theta_init", &v_theta0},
        {"theta_min", &v_tmin}, {"theta_max", &v_tmax}, {"duty_center", &v_center}, {"duty_min", &v_dmin},
        {"duty_max", &v_dmax}, {"dt", &v_dt}, {"watchdog_ticks", &v_watchdog}, {"telemetry_every", &v_every},
        {"delay_ticks", &v_delay}, {"gain_pos", &v_gp}, {"gain_neg", &v_gn}, {"bias", &v_bias},
        {"moment_limit", &v_mlimit}, {"phi0", &phi[0]}, {"phi1", &phi[1]}, {"phi2", &phi[2]},
        {"phi3", &phi[3]}, {"gam0", &gam[0]}, {"gam1", &gam[1]}, {"clock_ns", &v_clock},
        {"gamma_bias", &v_gbias}, {"gamma_lyapunov", &v_glyap}, {"normalization", &v_norm}, {"sigma", &v_sigma},
        {"split", &v_split}, {"bias_limit", &v_blimit},
    };
    const size_t nkeys = sizeof keys / sizeof keys[0];
    seg_params_t params;
    int len = sh_cmdline(line, sizeof line), word = 0, err;
    size_t pos = 0u, i;
    if (len < 0) {
        sh_write0("seg_board: no semihosting command line\n");
        return -1;
    }
    while (pos < (size_t)len) {
        size_t start, eq = 0u, k;
        while (pos < (size_t)len && line[pos] == ' ') {
            ++pos;
        }
        start = pos;
        while (pos < (size_t)len && line[pos] != ' ' && line[pos] != '\0') {
            if (line[pos] == '=' && eq == 0u) {
                eq = pos;
            }
            ++pos;
        }
        if (pos == start || word++ == 0) {
            continue; /* the first word is the image's path */
        }
        for (k = 0u; eq > start && k < nkeys; ++k) {
            if (same(keys[k].key, line + start, eq - start)) {
                break;
            }
        }
        if (eq <= start || k == nkeys || !parse_hex(line + eq + 1u, pos - eq - 1u, keys[k].value)) {
            return refuse("bad argument ", line + start, pos - start);
        }
    }
    if (!finite_in(v_every, 1.0, (double)SEG_APP_MAX_BATCH) || !finite_in(v_delay, 0.0, SEG_PLANT_DELAY_LEN - 1.0) ||
        !finite_in(v_segment, 0.0, 65535.0) || !finite_in(v_horizon, 0.0, 4294967295.0) ||
        !finite_in(v_watchdog, 0.0, 4294967295.0) || !finite_in(v_clock, 0.0, 9007199254740992.0)) {
        return refuse("telemetry_every must be 1..100, delay_ticks 0..127, segment 0..65535, clock_ns 0..2^53", "",
                      0u);
    }
    params.a1m = (float)v_a1m;
    params.a2m = (float)v_a2m;
    params.bm = (float)v_bm;
    params.hold_s = (float)v_hold;
    params.uc_limit = (float)v_uc;
    params.gamma = (float)v_gamma;
    params.theta_init = (float)v_theta0;
    params.theta_min = (float)v_tmin;
    params.theta_max = (float)v_tmax;
    params.duty_center = (float)v_center;
    params.duty_min = (float)v_dmin;
    params.duty_max = (float)v_dmax;
    params.dt_s = (float)v_dt;
    params.horizon_ticks = (uint32_t)v_horizon;
    params.watchdog_ticks = (uint32_t)v_watchdog;
    params.gamma_bias = (float)v_gbias; /* the law's gains; by default the MIT rule's, segment.law_gains("mit") */
    params.gamma_lyapunov = (float)v_glyap;
    params.normalization = (float)v_norm;
    params.sigma = (float)v_sigma;
    params.split = (float)v_split;
    params.bias_limit = (float)v_blimit;
    err = seg_app_init(&board_app, &params, (uint16_t)v_segment, (uint32_t)v_every);
    if (err != SEG_CTRL_OK) {
        sh_write0("seg_board: parameters refused: ");
        sh_write0(err == SEG_APP_ERR_TELEMETRY ? "telemetry_every" : seg_strerror(err));
        sh_write0("\n");
        return -1;
    }
    seg_plant_init(&board_plant);
    for (i = 0u; i < 4u; ++i) {
        board_plant.phi[i] = phi[i];
    }
    board_plant.gam[0] = gam[0];
    board_plant.gam[1] = gam[1];
    board_plant.gain_pos = v_gp;
    board_plant.gain_neg = v_gn;
    board_plant.bias = v_bias;
    board_plant.moment_limit = v_mlimit;
    board_plant.delay = (uint32_t)v_delay;
    board_clock0_ns = (uint64_t)v_clock;
    sh_write0("seg_board: segment ");
    sh_write_u32((uint32_t)v_segment);
    sh_write0(params.horizon_ticks ? " on USART1, x_d mode, telemetry every " : " on USART1, u_c mode, telemetry every ");
    sh_write_u32((uint32_t)v_every);
    sh_write0(" ticks\n");
    return 0;
}
