/*
 * seg_ctrl.h - the C99 core of one segment's 1 kHz embedded loop.
 *
 * The same loop as the Python node (segment/embedded/_loop.py, EmbeddedLoop.tick, with the laws of
 * segment/_laws.py and segment/_adaptive.py in the order of segment/_controller.py);
 * tests/test_firmware_ctrl.py and tests/test_firmware_laws.py replay simulated experiments
 * through both, tick by tick. Behaviour contract: docs/protocol.md section 6.
 *
 * Rules of this code: C99, float only (no double arithmetic anywhere), no heap, no OS or libc
 * calls, no global mutable state. The caller owns a seg_ctrl_t per segment; nothing is shared.
 * seg_offer_setpoint and seg_update on the same controller must not run concurrently (an ISR that
 * receives setpoints must not preempt seg_update of the same segment, or must hand its setpoint
 * over through its own mailbox). Build without -ffast-math / -ffinite-math-only (the non-finite
 * guards need isfinite); -ffp-contract=off keeps a target's results bit-identical to the host's.
 *
 * Units (SI, as in the Python code): angles [rad], rates [rad/s], time [s], inputs in the paper's
 * shifted duty units (u = duty - 50), duty [%], gamma [1/(rad^2 s)] (the paper's gamma in
 * 1/(deg^2 s) times (180/pi)^2, see segment.gamma_from_paper); the law family's gains as in
 * seg_params_t (segment.AdaptiveGains).
 *
 * One tick n (seg_update), in order:
 *   1. a pending setpoint (seg_offer_setpoint since the last tick, newest wins) is applied at the
 *      tick boundary: reference := value, u_ff := feedforward, last seq := seq, applied tick := n.
 *   2. watchdog: the segment is safe if no setpoint was ever applied (waiting), or if
 *      n - a > watchdog_ticks where a is the tick of the last applied setpoint. The tick at which
 *      a running segment becomes safe counts one trip (SEG_OUT_TRIPPED).
 *   3. x(n) is the caller's measurement; a non-finite x is a sensor fault: the laws use the last
 *      finite reading x(n-1) for x (0 before any), add no increment (step 4) and the reported x is
 *      that last finite reading.
 *   4. the laws, r = reference and u_ff = the applied feedforward (both 0 when safe):
 *      u_c mode (horizon_ticks = 0): u_c(n) = clip(r, -uc_limit, uc_limit)
 *      x_d mode (horizon_ticks = k > 0), r = x_d:
 *          a_R    = (x_d - 2 x_m(n) + x_m(n-k)) / (k dt)^2                          (eq. 9)
 *          u_c(n) = clip((a_R + a1m x_m(n) + a2m v_m(n)) / bm, -uc_limit, uc_limit)  (eq. 10)
 *          (x_m(n-k) = 0 for n < k, the history starts at rest)
 *      a non-finite u_c becomes 0.
 *      the adaptive law family (segment.adaptive_update, segment/_adaptive.py; every extra gain 0
 *      and split 0 is eq. (5) with the errata's sign, the MIT rule, to the bit), e = x_m(n) - x(n):
 *          r_x  = x_rate + (dt / (SEG_ERROR_RATE_FILTER_S + dt)) ((x(n) - x(n-1)) / dt - x_rate)
 *          inc  = gamma e x_m(n) dt / (1 + normalization x_m(n)^2)
 *                 + gamma_lyapunov (e + (v_m(n) - r_x) / a2m) u_c(n) dt
 *                 (0 if not finite, or if x(n) is not finite)
 *          theta(n)     = clip(theta(n-1) + [split = 0 or u_c >= 0] inc
 *                              - sigma (theta(n-1) - theta_init) dt, theta_min, theta_max)
 *          theta_neg(n) = the same from theta_neg(n-1), with [split = 0 or u_c < 0]
 *          theta0(n)    = clip(theta0(n-1) + gamma_bias e dt (0 if x(n) is not finite)
 *                              - sigma theta0(n-1) dt, -bias_limit, bias_limit)
 *          x_rate := r_x if x(n) is finite (else kept); x(n-1) := x(n) for the next tick.
 *          when safe, theta, theta_neg and theta0 keep their values (the rate filter runs on).
 *          The leakage (sigma) acts on a sensor-fault tick too, as segment.adaptive_update does.
 *      duty(n) = clip((u_c(n) theta_act + duty_center) + (theta0(n) + u_ff), duty_min, duty_max) [%],
 *          theta_act = theta(n) if u_c(n) >= 0 else theta_neg(n)   (eq. 4 with the bias and u_ff)
 *          a non-finite sum gives duty_center; when safe, duty(n) = duty_center.
 *      reference model, t = n dt:
 *          a = -a1m x_m - a2m v_m + bm u_c(n), held at 0 while t < hold_s             (eq. 6)
 *          x_m(n+1) = x_m + v_m dt + a dt^2 / 2                                        (eq. 7)
 *          v_m(n+1) = v_m + a dt                                                       (eq. 8)
 *   5. the caller writes duty(n) to the valves.
 * A non-finite x therefore yields finite outputs: no increment (theta unchanged but for the
 * leakage), duty from the gains as the laws give them (the segment keeps driving on the last
 * gains), the model advances as usual. Every expression is computed in the order written, in
 * float, as segment/_adaptive.py writes it (the host build is bit-identical to the Python node).
 *
 * The tick counter is uint32 and wraps after 2^32 ticks (49.7 days at 1 kHz); only the reported
 * tick wraps: the watchdog counts ticks since the last setpoint (saturating), the hold uses a
 * saturating age and the x_m history its own ring position, so the loop goes on as the Python
 * node's unbounded counter does.
 *
 * Differences from the Python node, by design: a non-finite setpoint (value or feedforward) is
 * ignored here (the node's decoder rejects it before the loop); the setpoint latency statistics and the sticky
 * sensor-fault flag live in the node, the per-tick flags are here.
 */
#ifndef SEG_CTRL_H
#define SEG_CTRL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/** Largest inverse-dynamics horizon k [ticks] (sizes the x_m history of every controller). */
#define SEG_MAX_HORIZON 32u

/** Time constant [s] of the low-pass on the measured rate in the Lyapunov law's error rate
 * (segment.ERROR_RATE_FILTER_S, the same number: a test compares them). */
#define SEG_ERROR_RATE_FILTER_S 0.005f

/** seg_params_check / seg_init / seg_set_params / seg_offer_setpoint results: 0 or one of these. */
#define SEG_CTRL_OK 0
#define SEG_ERR_NULL (-1)          /**< a NULL pointer */
#define SEG_ERR_NOT_FINITE (-2)    /**< a float parameter a1m .. dt_s is NaN or infinite; a non-finite setpoint */
#define SEG_ERR_A1M (-3)           /**< a1m <= 0 */
#define SEG_ERR_A2M (-4)           /**< a2m <= 0 */
#define SEG_ERR_BM (-5)            /**< bm <= 0 */
#define SEG_ERR_HOLD (-6)          /**< hold_s < 0 */
#define SEG_ERR_UC_LIMIT (-7)      /**< uc_limit <= 0 */
#define SEG_ERR_GAMMA (-8)         /**< gamma < 0 */
#define SEG_ERR_THETA_BOUNDS (-9)  /**< not theta_min <= theta_init <= theta_max */
#define SEG_ERR_DUTY_RANGE (-10)   /**< duty_min or duty_max outside 0..100 % */
#define SEG_ERR_DUTY_ORDER (-11)   /**< not duty_min < duty_center < duty_max */
#define SEG_ERR_DT (-12)           /**< dt_s <= 0 */
#define SEG_ERR_HORIZON (-13)      /**< horizon_ticks > SEG_MAX_HORIZON */
#define SEG_ERR_WATCHDOG (-14)     /**< watchdog_ticks < 1 */
#define SEG_ERR_HORIZON_CHANGED (-15) /**< seg_set_params: the horizon sizes the state, it cannot change */
#define SEG_ERR_GAMMA_BIAS (-16)     /**< gamma_bias < 0 or not finite */
#define SEG_ERR_GAMMA_LYAPUNOV (-17) /**< gamma_lyapunov < 0 or not finite */
#define SEG_ERR_NORMALIZATION (-18)  /**< normalization < 0 or not finite */
#define SEG_ERR_SIGMA (-19)          /**< sigma < 0 or not finite */
#define SEG_ERR_SPLIT (-20)          /**< split neither 0 nor 1 */
#define SEG_ERR_BIAS_LIMIT (-21)     /**< bias_limit < 0 or not finite */

/** seg_output_t.flags bits. */
#define SEG_OUT_SAFE 1u         /**< safe state at this tick: duty = duty_center, gains frozen, r = u_ff = 0 */
#define SEG_OUT_WAITING 2u      /**< no setpoint applied yet (a kind of safe) */
#define SEG_OUT_TRIPPED 4u      /**< the watchdog tripped at this tick (running -> safe) */
#define SEG_OUT_SENSOR_FAULT 8u /**< x(n) was not finite */
#define SEG_OUT_APPLIED 16u     /**< a setpoint was applied at this tick's boundary */

/** Controller settings of one segment (segment.ControllerParams, plus the horizon and watchdog). */
typedef struct {
    float a1m;           /**< reference model stiffness [1/s^2] (paper 4000), > 0 */
    float a2m;           /**< reference model damping [1/s] (paper 460), > 0 */
    float bm;            /**< reference model gain [rad/(s^2 duty unit)] (80 sine, 100 steps), > 0 */
    float hold_s;        /**< start hold [s]: the model's acceleration is 0 while t < hold_s (0.05), >= 0 */
    float uc_limit;      /**< bound on u_c [duty units] (30), > 0 */
    float gamma;         /**< MIT-rule gain, SI [1/(rad^2 s)], >= 0 */
    float theta_init;    /**< adaptive gain at start [-], theta_min <= theta_init <= theta_max */
    float theta_min;     /**< theta guard, lower [-] */
    float theta_max;     /**< theta guard, upper [-] */
    float duty_center;   /**< eq. (4) offset [%] (50) */
    float duty_min;      /**< valve clamp, lower [%] (20), 0..100, < duty_center */
    float duty_max;      /**< valve clamp, upper [%] (80), 0..100, > duty_center */
    float dt_s;          /**< tick [s] (0.001), > 0 */
    uint32_t horizon_ticks;  /**< 0: u_c mode (MRAC on the given u_c); k > 0: x_d mode, eq. (9) horizon */
    uint32_t watchdog_ticks; /**< setpoint timeout W [ticks] (100), >= 1 */
    /* The adaptive law family's extra gains (segment.AdaptiveGains, segment.law_gains): all 0 and
     * split 0 is the paper's MIT rule (a zero-initialized tail gives it). */
    float gamma_bias;     /**< bias adaptation gain [duty units/(rad s)], theta0' = gamma_bias e, >= 0 */
    float gamma_lyapunov; /**< Lyapunov-rule gain [1/(rad s duty unit)], >= 0 */
    float normalization;  /**< MIT-increment normalization [1/rad^2] (1/alpha), >= 0 */
    float sigma;          /**< leakage [1/s] of theta, theta_neg toward theta_init and of theta0 toward 0, >= 0 */
    float split;          /**< 1: theta for u_c >= 0 and theta_neg for u_c < 0 adapt apart; 0: one gain */
    float bias_limit;     /**< bound on |theta0| [duty units] (6), >= 0 */
} seg_params_t;

/**
 * One segment's controller, owned by the caller; change it only through the functions below
 * (reading any field is fine).
 */
typedef struct {
    seg_params_t params;
    float x_m;            /**< reference model angle x_m(n) [rad] for the next tick n */
    float v_m;            /**< reference model rate v_m(n) [rad/s] */
    float theta;          /**< adaptive gain theta(n-1) [-] (the u_c >= 0 gain) */
    float reference;      /**< last applied setpoint: u_c [duty units] or x_d [rad] */
    float pending_value;  /**< setpoint waiting for the next tick boundary */
    float feedforward;    /**< u_ff of the last applied setpoint [duty units] (the second channel) */
    float pending_feedforward; /**< u_ff waiting with pending_value */
    float theta_neg;      /**< the gain used while u_c < 0, theta_neg(n-1) [-] (= theta unless split) */
    float theta_bias;     /**< theta0(n-1), the adapted bias [duty units] */
    float x_prev;         /**< x(n-1): the last finite reading [rad] (0 before any): the laws' and the reported x */
    float x_rate;         /**< the low-passed measured rate [rad/s] (segment.AdaptiveState.x_rate) */
    float xm_history[SEG_MAX_HORIZON + 1u]; /**< x_m of the last k + 1 ticks, slot ring_pos = x_m(n) */
    uint32_t ring_pos;    /**< n mod (k + 1) */
    uint32_t tick;        /**< the next tick n (wraps) */
    uint32_t age_ticks;   /**< n, saturating at UINT32_MAX: t = age dt for the hold */
    uint32_t since_applied; /**< n - tick of the last applied setpoint, saturating */
    uint32_t pending_seq;
    uint32_t has_pending; /**< 1 while a setpoint waits */
    uint32_t ever_set;    /**< 1 once a setpoint was applied */
    uint32_t safe;        /**< 1 in the safe state (also while waiting) */
    uint32_t last_seq;    /**< seq of the last applied setpoint */
    uint32_t applied_tick; /**< tick of the last applied setpoint */
    uint32_t applied;     /**< setpoints applied */
    uint32_t trips;       /**< watchdog trips (running -> safe transitions) */
} seg_ctrl_t;

/** What one tick produced (the Python node's sample row x, x_m, v_m, theta, u_c, duty). */
typedef struct {
    uint32_t tick;  /**< n */
    uint32_t flags; /**< SEG_OUT_* */
    float x;        /**< reported x(n) [rad]: the reading, or the last finite one */
    float x_m;      /**< x_m(n) [rad] */
    float v_m;      /**< v_m(n) [rad/s] */
    float theta;    /**< theta(n) [-] */
    float u_c;      /**< u_c(n) [duty units] */
    float duty;     /**< duty(n) [%], within duty_min..duty_max; write it to the valves */
} seg_output_t;

/** 0 if the settings are valid, else the SEG_ERR_* of the first violated rule (in the order listed). */
int seg_params_check(const seg_params_t *params);

/**
 * Validate params and start ctrl: model at rest, history 0, theta = theta_neg = theta_init, bias,
 * rate and x(n-1) 0, tick 0, waiting (safe until the first setpoint). On error ctrl is left as it was.
 */
int seg_init(seg_ctrl_t *ctrl, const seg_params_t *params);

/**
 * Replace the settings (a config write): validated; the gains (theta, theta_neg, theta0), the
 * rate filter, the model state, the history, the watchdog state and any pending setpoint are kept; the new watchdog_ticks applies from the next
 * tick. The horizon cannot change (SEG_ERR_HORIZON_CHANGED). On error nothing changes.
 */
int seg_set_params(seg_ctrl_t *ctrl, const seg_params_t *params);

/** Back to the state seg_init gave, with the current settings (counters cleared). */
void seg_reset(seg_ctrl_t *ctrl);

/**
 * Offer a setpoint (u_c [duty units] in u_c mode, x_d [rad] in x_d mode), the coordinator's
 * second channel u_ff [duty units] (added to the duty past the reference model; 0 for none) and
 * its seq; both are applied at the next seg_update's tick boundary, a later offer before it
 * replaces them. A non-finite value or feedforward is ignored (SEG_ERR_NOT_FINITE; a pending
 * one stays); else SEG_CTRL_OK.
 */
int seg_offer_setpoint(seg_ctrl_t *ctrl, float value, float feedforward, uint32_t seq);

/** Run tick n with the measured angle x(n) [rad] (NaN for a failed read); see the top of this file. */
seg_output_t seg_update(seg_ctrl_t *ctrl, float x_measured);

/** A short text for a SEG_ERR_* code (static, read-only). */
const char *seg_strerror(int code);

/** sizeof of the public structs, for bindings: 0 seg_params_t, 1 seg_ctrl_t, 2 seg_output_t; else 0. */
size_t seg_struct_size(int which);

#ifdef __cplusplus
}
#endif

#endif /* SEG_CTRL_H */
