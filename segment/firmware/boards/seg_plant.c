/* seg_plant.c - the simulated actuator; see seg_plant.h. The same arithmetic as host/seg_sil.c. */
#include "seg_plant.h"

static double magnitude(double u)
{
    return u < 0.0 ? -u : u;
}

static double soft_limit(double u, double limit)
{
    const double knee = 0.8 * limit, span = limit - knee, mag = magnitude(u);
    const double z = mag > knee ? (mag - knee) / span : 0.0;
    const double out = mag < knee + span * z / (1.0 + z) ? mag : knee + span * z / (1.0 + z);
    return u < 0.0 ? -out : out;
}

void seg_plant_init(seg_plant_t *p)
{
    uint32_t i;
    p->tick = 0u;
    p->x = 0.0;
    p->v = 0.0;
    for (i = 0u; i < SEG_PLANT_DELAY_LEN; ++i) {
        p->line[i] = 50.0f;
    }
}

float seg_plant_angle(const seg_plant_t *p)
{
    return (float)p->x;
}

void seg_plant_step(seg_plant_t *p, float duty)
{
    const float d = duty < 20.0f ? 20.0f : (duty > 80.0f ? 80.0f : duty);
    double u, m, x, v;
    p->line[p->tick % SEG_PLANT_DELAY_LEN] = d;
    u = (double)p->line[(p->tick - p->delay) % SEG_PLANT_DELAY_LEN] - 50.0;
    u = (u >= 0.0 ? p->gain_pos : p->gain_neg) * u + p->bias;
    m = soft_limit(u, p->moment_limit);
    x = p->phi[0] * p->x + p->phi[1] * p->v + p->gam[0] * m;
    v = p->phi[2] * p->x + p->phi[3] * p->v + p->gam[1] * m;
    p->x = x;
    p->v = v;
    p->tick += 1u;
}
