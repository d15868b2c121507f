/*
 * seg_board.h - a segment board: the hooks a board implements, and the portable segment
 * application (seg_app) that runs on top of them.
 *
 * The application is the firmware's main loop, the same on every board: bytes from the UART go
 * through the COBS splitter into the setpoint receiver (seg_rx, then seg_offer_setpoint) or the
 * config handler (reads and writes); each 1 kHz tick reads the sensor hook, runs seg_update,
 * writes the valve hook, collects the telemetry batch, and then does at most one piece of frame
 * work: encode a finished telemetry batch or the diagnostics (every SEG_APP_DIAGNOSTICS_EVERY
 * ticks), COBS-frame such a frame onto the UART (in the next tick when it is longer than
 * SEG_APP_SHORT_FRAME), or answer one config query. Spreading the work bounds the worst tick: a
 * tick that receives a setpoint and a config query does one of those, never all of them (a
 * telemetry batch reaches the line 1-2 ticks after its last tick, a config answer within a few).
 *
 * A board supplies the timer interrupt that calls seg_app_receive (or seg_app_receive_frame)
 * and seg_app_tick (in that order, from the same context: they must not preempt each other),
 * the UART driver, and four hooks:
 *
 *   seg_board_read_angle   the curvature sensor [rad], converted before the tick; NAN for a failed read
 *   seg_board_write_duty   the two 3/2 valves' PWM: inflate at duty [%], deflate at 100 - duty
 *   seg_board_uart_send    queue bytes for the UART (interrupt, DMA or a main-loop drain); must
 *                          not block the tick: drop what does not fit and count it
 *   seg_board_now_ns       a monotonic clock [ns] for the frames' stamps
 *
 * C99, no heap, no OS, no global state here: the board owns one seg_app_t (static storage).
 *
 * Diagnostics frames carry R = SEG_APP_N_COUNTERS counters: [0, 11) the setpoint receiver's
 * rejections by reason (transport.REJECT_REASONS order, as a Python node sends them), [11, 22)
 * the config receiver's, then: frames that were not valid COBS, runs longer than the receive
 * buffer (SEG_APP_RX_FRAME decoded bytes), config writes seg_set_params refused, the losses the
 * board's UART driver counts (seg_app_t.uart_dropped: overruns, received frames without room,
 * bytes of frames the transmit queue could not take), telemetry batches and config answers
 * dropped because the line could not keep up.
 */
#ifndef SEG_BOARD_H
#define SEG_BOARD_H

#include <stddef.h>
#include <stdint.h>

#include "seg_cobs.h"
#include "seg_ctrl.h"
#include "seg_wire.h"

#ifdef __cplusplus
extern "C" {
#endif

/** Most ticks in one telemetry batch. */
#define SEG_APP_MAX_BATCH 100u
/** Longest decoded frame the receive path takes [bytes]; longer runs count as overflows. */
#define SEG_APP_RX_FRAME 256u
/** An encoded telemetry frame up to this long [bytes] is COBS-framed in the tick that encodes it. */
#define SEG_APP_SHORT_FRAME 128u
/** Config answers that can wait for their tick. */
#define SEG_APP_REPLIES 4u
/** A diagnostics frame every this many ticks, at the ticks with n mod it = SEG_APP_DIAGNOSTICS_PHASE. */
#define SEG_APP_DIAGNOSTICS_EVERY 1000u
#define SEG_APP_DIAGNOSTICS_PHASE 500u
/** Counter indices of the diagnostics frame (see the top of this file). */
#define SEG_APP_C_CONFIG SEG_N_REASONS
#define SEG_APP_C_COBS (2u * SEG_N_REASONS)
#define SEG_APP_C_OVERFLOW (SEG_APP_C_COBS + 1u)
#define SEG_APP_C_REFUSED (SEG_APP_C_COBS + 2u)
#define SEG_APP_C_UART_DROPPED (SEG_APP_C_COBS + 3u)
#define SEG_APP_C_TELEMETRY_DROPPED (SEG_APP_C_COBS + 4u)
#define SEG_APP_C_REPLIES_DROPPED (SEG_APP_C_COBS + 5u)
#define SEG_APP_N_COUNTERS (SEG_APP_C_COBS + 6u)

/* -- the hooks: every board implements these four -- */
float seg_board_read_angle(void);
void seg_board_write_duty(float duty);
void seg_board_uart_send(const uint8_t *data, size_t n);
uint64_t seg_board_now_ns(void);

/** A config answer waiting for its tick. */
typedef struct {
    uint32_t seq;
    seg_config_t config;
} seg_app_reply_t;

/** One segment's application state; the board owns it (static storage), nothing else is kept. */
typedef struct {
    seg_ctrl_t ctrl;
    seg_rx_t setpoints;            /**< sequenced, this segment and mode */
    seg_rx_t config;               /**< config frames, unsequenced, this segment */
    seg_splitter_t splitter;
    uint8_t rx_frame[SEG_COBS_MAX_ENCODED(SEG_APP_RX_FRAME)]; /**< the splitter's buffer: one encoded frame */
    uint8_t decoded[SEG_APP_RX_FRAME + 1u];
    seg_sample_t batch[2][SEG_APP_MAX_BATCH]; /**< the batch being filled, and the one waiting to be encoded */
    seg_telemetry_t waiting;       /**< the waiting batch's header (count 0: none) */
    uint64_t waiting_stamp_ns;     /**< when its last tick had run */
    uint8_t frame[SEG_TELEMETRY_FRAME_SIZE(SEG_APP_MAX_BATCH)]; /**< an encoded frame waiting for COBS */
    size_t frame_len;              /**< its length, 0: none */
    uint8_t tx_frame[SEG_COBS_MAX_ENCODED(SEG_TELEMETRY_FRAME_SIZE(SEG_APP_MAX_BATCH)) + 2u];
    seg_app_reply_t replies[SEG_APP_REPLIES];
    uint32_t reply_first, reply_count;
    uint32_t fill;                 /**< index of the batch being filled */
    uint32_t telemetry_every;      /**< ticks per telemetry batch, 1..SEG_APP_MAX_BATCH */
    uint32_t in_batch, batch_first, batch_flags;
    uint32_t telemetry_seq;
    uint32_t diagnostics_due;
    uint32_t cobs_invalid;         /**< frames that were not valid COBS */
    uint32_t config_refused;       /**< config writes seg_set_params refused (no answer is sent) */
    uint32_t telemetry_dropped;    /**< batches replaced before they were encoded */
    uint32_t replies_dropped;      /**< config queries not answered: SEG_APP_REPLIES were waiting */
    uint32_t missed_ticks;         /**< kept by the board (ticks its timer lost or ran late) */
    uint32_t uart_dropped;         /**< kept by the board (what its UART driver lost) */
    uint32_t tx_dropped;           /**< frames seg_board_uart_send was not given (encoding failed) */
    uint16_t segment_id;
} seg_app_t;

/** seg_app_init's result for a telemetry_every outside 1..SEG_APP_MAX_BATCH. */
#define SEG_APP_ERR_TELEMETRY (-100)

/**
 * Start the application: the controller with `params`, the setpoint receiver in the mode the
 * horizon implies (u_c for 0, x_d otherwise), a telemetry batch every `telemetry_every` ticks.
 * Returns SEG_CTRL_OK, a SEG_ERR_* of seg_init, or SEG_APP_ERR_TELEMETRY.
 */
int seg_app_init(seg_app_t *app, const seg_params_t *params, uint16_t segment_id, uint32_t telemetry_every);

/** Bytes received on the UART, any number: complete frames are handled now (setpoints offered,
 * config writes applied, config answers queued). Call it from the context that calls
 * seg_app_tick, before the tick. */
void seg_app_receive(seg_app_t *app, const uint8_t *bytes, size_t n);

/** One COBS-encoded frame (without its delimiters), handled as seg_app_receive handles the
 * frames it splits. For a board whose receive interrupt splits the byte stream itself
 * (seg_splitter_push on app->splitter, which then belongs to the interrupt) and queues whole
 * frames for the tick: the tick calls this for each. */
void seg_app_receive_frame(seg_app_t *app, const uint8_t *encoded, size_t n);

/** One 1 kHz tick: sensor hook, seg_update, valve hook, the telemetry batch, then at most one
 * piece of frame work (see the top of this file). */
seg_output_t seg_app_tick(seg_app_t *app);

/** The diagnostics counters (SEG_APP_N_COUNTERS of them, see the top of this file) into `out`. */
void seg_app_counters(const seg_app_t *app, uint32_t out[SEG_APP_N_COUNTERS]);

#ifdef __cplusplus
}
#endif

#endif /* SEG_BOARD_H */
