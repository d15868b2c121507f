/*
 * STM32F405RG (the QEMU netduinoplus2 board, and any STM32F405/407 with 1 MB of flash):
 * the vector table and code in flash at 0x08000000 (aliased at 0 at boot), data and bss in the
 * 128 KB of SRAM1 + SRAM2 at 0x20000000, the main stack at its top. No heap: nothing defines
 * _sbrk or a heap region, so a call that needs one (malloc, printf) fails to link.
 */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}

_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 16K;  /* the tick runs on the main stack (interrupts): keep this much free */

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH

    .text :
    {
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

    .data :
    {
        . = ALIGN(4);
        _sdata = .;
        *(.data*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH
    _sidata = LOADADDR(.data);

    .bss (NOLOAD) :
    {
        . = ALIGN(4);
        _sbss = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM

    ASSERT(_ebss + _min_stack <= _estack, "data + bss leave less than _min_stack for the stack")

    /DISCARD/ : { *(.ARM.attributes.dummy) }
}
