/*
 * stm32f4.h - the few STM32F405 and Cortex-M4 registers the netduinoplus2 board uses
 * (RM0090, PM0214). Everything is a fixed address; no vendor headers needed.
 */
#ifndef STM32F4_H
#define STM32F4_H

#include <stdint.h>

#define STM_REG(addr) (*(volatile uint32_t *)(addr))

/* Cortex-M4 system control space */
#define SYST_CSR STM_REG(0xE000E010u) /* SysTick control and status */
#define SYST_RVR STM_REG(0xE000E014u) /* reload value */
#define SYST_CVR STM_REG(0xE000E018u) /* current value */
#define SYST_CSR_ENABLE 1u
#define SYST_CSR_TICKINT 2u
#define SYST_CSR_CLKSOURCE 4u /* the processor clock */
#define SYST_CSR_COUNTFLAG (1u << 16)
#define SCB_VTOR STM_REG(0xE000ED08u)
#define SCB_SHPR3 STM_REG(0xE000ED20u) /* bits 31:24 SysTick priority */
#define SCB_CPACR STM_REG(0xE000ED88u) /* bits 23:20 CP10, CP11 access (the FPU) */
#define NVIC_ISER(n) STM_REG(0xE000E100u + 4u * (n))
#define NVIC_IPR_BYTE(irq) (*(volatile uint8_t *)(0xE000E400u + (irq)))
#define DWT_CTRL STM_REG(0xE0001000u)
#define DWT_CYCCNT STM_REG(0xE0001004u)
#define DEMCR STM_REG(0xE000EDFCu)
#define DEMCR_TRCENA (1u << 24)

/* RCC clock enables */
#define RCC_AHB1ENR STM_REG(0x40023830u)
#define RCC_APB1ENR STM_REG(0x40023840u)
#define RCC_APB2ENR STM_REG(0x40023844u)
#define RCC_AHB1ENR_GPIOAEN 1u
#define RCC_APB1ENR_TIM2EN 1u
#define RCC_APB2ENR_USART1EN (1u << 4)

/* GPIOA: PA9 USART1_TX, PA10 USART1_RX (alternate function 7) */
#define GPIOA_MODER STM_REG(0x40020000u)
#define GPIOA_AFRH STM_REG(0x40020024u)

/* USART1 on APB2 (84 MHz on a 168 MHz STM32F405) */
#define USART1_SR STM_REG(0x40011000u)
#define USART1_DR STM_REG(0x40011004u)
#define USART1_BRR STM_REG(0x40011008u)
#define USART1_CR1 STM_REG(0x4001100Cu)
#define USART_SR_ORE (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TXE (1u << 7)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_UE (1u << 13)
#define USART1_IRQN 37u

/* TIM2, a 32-bit timer: the instruction counter under QEMU -icount (see bench.c) */
#define TIM2_CR1 STM_REG(0x40000000u)
#define TIM2_EGR STM_REG(0x40000014u)
#define TIM2_CNT STM_REG(0x40000024u)
#define TIM2_PSC STM_REG(0x40000028u)
#define TIM2_ARR STM_REG(0x4000002Cu)

/* the core clock the board runs at [Hz] (QEMU's netduinoplus2 model, and a STM32F405 on its PLL) */
#define STM_SYSCLK_HZ 168000000u

#endif /* STM32F4_H */
