/*
 * startup.c - reset and vector table of the STM32F405 (netduinoplus2) board image.
 *
 * Reset: the FPU on (CPACR CP10/CP11 full access, before any floating-point instruction), .data
 * copied from flash, .bss zeroed, then main(); its return value is the exit status. No C library
 * start-up, no heap, no constructors.
 * A fault ends the emulation with status 1 and its name on the semihosting console (QEMU); on
 * hardware without a probe, replace fault_exit with a reset or a safe-state loop.
 */
#include <stdint.h>

#include "semihost.h"
#include "stm32f4.h"

extern uint32_t _estack[], _sidata[], _sdata[], _edata[], _sbss[], _ebss[];
int main(void);

void Reset_Handler(void);
void Default_Handler(void);
void HardFault_Handler(void);
void SysTick_Handler(void) __attribute__((weak, alias("Default_Handler")));
void USART1_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));

#define N_IRQ 82u

typedef struct {
    uint32_t *initial_sp;
    void (*system[15])(void);
    void (*irq[N_IRQ])(void);
} vector_table_t;

__attribute__((section(".isr_vector"), used)) const vector_table_t vector_table = {
    _estack,
    {
        Reset_Handler, Default_Handler /* NMI */, HardFault_Handler, HardFault_Handler /* MemManage */,
        HardFault_Handler /* BusFault */, HardFault_Handler /* UsageFault */, 0, 0, 0, 0,
        Default_Handler /* SVCall */, Default_Handler /* DebugMon */, 0, Default_Handler /* PendSV */,
        SysTick_Handler,
    },
    {
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 0.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 4.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 8.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 12.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 16.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 20.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 24.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 28.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 32.. */
        Default_Handler, USART1_IRQHandler, Default_Handler, Default_Handler, /* IRQ 36.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 40.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 44.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 48.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 52.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 56.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 60.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 64.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 68.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 72.. */
        Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* IRQ 76.. */
        Default_Handler, Default_Handler, /* IRQ 80.. */
    },
};

static void fault_exit(const char *what)
{
    sh_write0("seg_board: ");
    sh_write0(what);
    sh_write0("\n");
    sh_exit(1);
}

void Default_Handler(void)
{
    fault_exit("unexpected interrupt");
}

void HardFault_Handler(void)
{
    fault_exit("fault");
}

void Reset_Handler(void)
{
    uint32_t *src = _sidata, *dst = _sdata;
    SCB_CPACR |= 0xFu << 20; /* CP10 and CP11: full access to the FPU */
    __asm__ __volatile__("dsb\n\tisb" ::: "memory");
    while (dst < _edata) {
        *dst++ = *src++;
    }
    for (dst = _sbss; dst < _ebss; ++dst) {
        *dst = 0u;
    }
    sh_exit(main()); /* main returns only on an error, or from a replay or bench image */
}
