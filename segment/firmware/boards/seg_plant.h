/*
 * seg_plant.h - a simulated actuator, the plant stand-in of a board without valves and sensor
 * (the QEMU board; host/seg_sil.c has the same one for the host SIL).
 *
 * The sims plant's chain without drift and sensor noise: duty clamp to 20..80 %, dead time
 * (`delay` ticks), u = duty - 50, chamber asymmetry (gain_pos for u >= 0, gain_neg below) and
 * bias, the soft moment limit, then the exact ZOH core [x, v](n+1) = Phi [x, v](n) + Gamma m(n)
 * with Phi, Gamma from sims.discretize. Double precision: it is the world, not the firmware (on
 * a Cortex-M4F, libgcc's IEEE software doubles: the same numbers as the host's).
 */
#ifndef SEG_PLANT_H
#define SEG_PLANT_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SEG_PLANT_DELAY_LEN 128u /* the dead time is below this many ticks */

typedef struct {
    double phi[4], gam[2];     /* ZOH matrices, row-major Phi, then Gamma */
    double gain_pos, gain_neg; /* [-] */
    double bias;               /* [duty units] */
    double moment_limit;       /* [duty units] */
    uint32_t delay;            /* dead time [ticks], < SEG_PLANT_DELAY_LEN */
    uint32_t tick;             /* steps taken */
    double x, v;               /* angle [rad], rate [rad/s] */
    float line[SEG_PLANT_DELAY_LEN];
} seg_plant_t;

/* At rest, the dead-time line full of 50 % (both valves half open). */
void seg_plant_init(seg_plant_t *p);

/* The measured angle [rad] for this tick. */
float seg_plant_angle(const seg_plant_t *p);

/* One 1 ms step with the valves at `duty` [%]. */
void seg_plant_step(seg_plant_t *p, float duty);

#ifdef __cplusplus
}
#endif

#endif /* SEG_PLANT_H */
