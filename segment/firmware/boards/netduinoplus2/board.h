/*
 * board.h - the netduinoplus2 (STM32F405, Cortex-M4F at 168 MHz) board under QEMU: its UART
 * driver, its 1 kHz SysTick and its provisioning, around the portable seg_app (../seg_board.h).
 *
 * main.c runs the segment: board_init, then board_run (never returns). bench.c drives
 * board_tick itself to count instructions under QEMU -icount.
 */
#ifndef BOARD_H
#define BOARD_H

#include <stddef.h>
#include <stdint.h>

#include "seg_board.h"
#include "seg_plant.h"

/* Received frames the interrupt can queue, and the most bytes of frames one tick takes (at least
 * one frame; 1 Mbaud brings 100 B/ms). */
#define BOARD_RX_FRAMES 8u
#define BOARD_RX_PER_TICK 128u
/* UART transmit ring [bytes]: a whole frame goes in or none of it. */
#define BOARD_TX_RING 4096u
/* 1: the board is QEMU's model (see board.c's UART driver); 0: a real STM32F405. */
#ifndef BOARD_QEMU
#define BOARD_QEMU 1
#endif
/* Most ticks one SysTick interrupt runs to catch up with the clock. */
#define BOARD_MAX_CATCH_UP 50u
/* TIM2's input clock [Hz]: QEMU's STM32F405 model clocks its timers at 1 GHz; a real F405 at
 * 168 MHz with APB1 = HCLK / 4 clocks TIM2 at 84 MHz (build with -DBOARD_TIM2_HZ=84000000u). */
#ifndef BOARD_TIM2_HZ
#define BOARD_TIM2_HZ 1000000000u
#endif

extern seg_app_t board_app;
/* the plant stand-in behind the sensor and valve hooks (sensor_valves.c) */
extern seg_plant_t board_plant;

/*
 * Settings from the semihosting command line (QEMU -append): words key=0xHHHHHHHHHHHHHHHH, the
 * bits of an IEEE double, with host/seg_sil.c's keys (segment, horizon, a1m, ..., gam1). Starts
 * the application and the plant. 0, or -1 after printing why.
 */
int board_init(void);
/* The UART (USART1, 1 Mbaud, receive interrupt), SysTick at 1 kHz, then the main loop: drain the
 * transmit ring, sleep. Never returns. */
void board_run(void);
/* One tick, the body of the SysTick interrupt: up to BOARD_RX_PER_TICK bytes of received frames
 * through seg_app_receive_frame, then seg_app_tick. */
void board_tick(void);
/* A received byte through the splitter, as the receive interrupt does; 1 when it completed a
 * frame (queued for the tick). */
int board_rx_push(uint8_t byte);
/* 1 while the receive queue has room for another frame. */
int board_rx_room(void);
/* Write what the transmit ring holds to the UART while it takes bytes. */
void board_tx_poll(void);

#endif /* BOARD_H */
