/*
 * sensor_valves.c - the netduinoplus2 board's sensor and valve hooks. QEMU has no valves and no
 * curvature sensor, so the hooks drive the plant stand-in (../seg_plant.c, the host SIL's
 * simulated actuator): the angle it reports is the plant's, the duty steps the plant. A real
 * board replaces this file: an ADC read converted to radians, and two timer PWM channels.
 */
#include "board.h"

seg_plant_t board_plant;

float seg_board_read_angle(void)
{
    return seg_plant_angle(&board_plant);
}

void seg_board_write_duty(float duty)
{
    seg_plant_step(&board_plant, duty);
}
