/*
 * startup.c: the start-up code of the golden example on QEMU's Cortex-M boards (mps2-an500,
 * Cortex-M7; mps3-an547, Cortex-M55), with newlib and its semihosting library (librdimon):
 * the vector table, the reset handler, the fault handlers and the heap (_sbrk).
 *
 * The symbols it uses come from the board's linker script (an500.ld, an547.ld, common.ld):
 *   _stack_start              the top of the stack (the initial stack pointer)
 *   _stack_end                the bottom of the stack
 *   _sidata                   where the initial values of .data lie in flash
 *   _sdata, _edata            .data in RAM
 *   _sbss, _ebss              .bss in RAM
 *   _sarena, _earena          the arena's section (.o3n_arena) in its own region, ARENA
 *   _heap_start, _heap_end    the heap (16 KiB) that malloc gets its memory from
 */
#include <errno.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

/* From the linker script. */
extern uint32_t _stack_start[], _stack_end[];
extern uint32_t _sidata[], _sdata[], _edata[];
extern uint32_t _sbss[], _ebss[];
extern uint32_t _sarena[], _earena[];
extern uint8_t _heap_start[], _heap_end[];

/* From newlib's librdimon: opens stdin, stdout and stderr on the debugger's (QEMU's)
 * console, so that stdio works over semihosting. */
extern void initialise_monitor_handles(void);

int main(void);
void Reset_Handler(void);
void HardFault_Handler(void);
void Default_Handler(void);
void *_sbrk(ptrdiff_t increment);
size_t board_stack_high_water(void);

/* What the unused stack is painted with (board_stack_high_water looks for the first word
 * that no longer holds it). */
#define STACK_PAINT 0x5AA55AA5u

/* The exit codes of a fault (the Rust firmware in firmware-sim/ uses the same). */
#define EXIT_HARD_FAULT 4
#define EXIT_EXCEPTION 5

/* ---- The vector table -------------------------------------------------------------------- */

/* An entry of the vector table: the initial stack pointer (entry 0) or a handler. */
typedef union Vector {
    void *stack_pointer;
    void (*handler)(void);
} Vector;

/* The Cortex-M system exceptions (entries 0 to 15). The program enables no interrupt, so the
 * table stops there; a firmware appends its device's interrupt handlers. The linker script
 * places .vectors at the start of flash (address 0), where the CPU looks for it at reset. */
__attribute__((section(".vectors"), used)) const Vector vector_table[16] = {
    {.stack_pointer = _stack_start}, /*  0: initial stack pointer */
    {.handler = Reset_Handler},      /*  1: reset */
    {.handler = Default_Handler},    /*  2: NMI */
    {.handler = HardFault_Handler},  /*  3: HardFault */
    {.handler = Default_Handler},    /*  4: MemManage */
    {.handler = Default_Handler},    /*  5: BusFault */
    {.handler = Default_Handler},    /*  6: UsageFault */
    {.handler = Default_Handler},    /*  7: SecureFault (Armv8-M), reserved on Armv7-M */
    {0},                             /*  8: reserved */
    {0},                             /*  9: reserved */
    {0},                             /* 10: reserved */
    {.handler = Default_Handler},    /* 11: SVCall */
    {.handler = Default_Handler},    /* 12: DebugMonitor */
    {0},                             /* 13: reserved */
    {.handler = Default_Handler},    /* 14: PendSV */
    {.handler = Default_Handler},    /* 15: SysTick */
};

/* ---- Reset --------------------------------------------------------------------------------- */

/* The rest of the start-up, after the FPU is on: C code from here may use float registers. */
static void __attribute__((noinline, noreturn)) start(void)
{
    uint32_t *src, *dst;

    /* 1. Initialised statics: copy their values from flash into RAM. */
    for (src = _sidata, dst = _sdata; dst < _edata;) {
        *dst++ = *src++;
    }
    /* 2. Zero-initialised statics: .bss (the handles, newlib's), and the arena in its own
     *    region (491.5 KiB; a static without an initialiser is zero in C, though the library
     *    itself needs no initialised arena). One loop each: nothing relies on the two regions
     *    lying back to back (on an STM32H743 they do not). */
    for (dst = _sbss; dst < _ebss;) {
        *dst++ = 0;
    }
    for (dst = _sarena; dst < _earena;) {
        *dst++ = 0;
    }
    /* 3. Paint the stack below this frame (leaving 64 bytes of margin), so that
     *    board_stack_high_water can tell how deep it was ever used. */
    {
        uint32_t *sp;
        __asm__ volatile("mov %0, sp" : "=r"(sp));
        for (dst = _stack_end; dst < sp - 16;) {
            *dst++ = STACK_PAINT;
        }
    }
    /* 4. stdio over semihosting (printf, fopen of the frame files). */
    initialise_monitor_handles();
    /* 5. The program; exit() flushes stdio and ends the QEMU run with main's result. */
    exit(main());
}

/* The CPU starts here, with the stack pointer from entry 0 of the vector table. */
void Reset_Handler(void)
{
    /* The FPU (and, on the Cortex-M55, the vector extension) is off at reset: any float
     * instruction would fault. Enable it before anything else, in particular before any code
     * compiled with -mfloat-abi=hard (the Rust library, newlib, the copy loops of start(),
     * which the compiler may vectorise or turn into memcpy calls). This function itself does
     * no float work: start() is a separate, not inlined function. CPACR (0xE000ED88) bits 20-23: CP10 and CP11 full
     * access. The DSB makes the write complete, the ISB makes the following instructions
     * see it. */
    volatile uint32_t *const cpacr = (volatile uint32_t *)0xE000ED88u;
    *cpacr |= 0xFu << 20;
    __asm__ volatile("dsb\n\tisb" ::: "memory");
#if defined(__ARM_ARCH_8M_MAIN__) || defined(__ARM_ARCH_8_1M_MAIN__)
    /* Armv8-M (the Cortex-M55): the stack limit register faults a push below the stack's
     * 64 KiB instead of letting it run off the bottom of RAM. */
    __asm__ volatile("msr msplim, %0" ::"r"(_stack_end));
#endif
    start();
}

/* ---- Faults --------------------------------------------------------------------------------- */

/* Ends the QEMU run with `code`, by semihosting SYS_EXIT_EXTENDED (0x20) with the reason
 * ADP_Stopped_ApplicationExit (0x20026). Called from the fault handlers, it touches nothing
 * of newlib's (whose state the fault may have left inconsistent) and prints nothing. */
static void __attribute__((noreturn)) semihosting_exit(int code)
{
    uint32_t block[2];
    register uint32_t op __asm__("r0") = 0x20u;
    register uint32_t *arg __asm__("r1") = block;

    block[0] = 0x20026u;
    block[1] = (uint32_t)code;
    __asm__ volatile("bkpt 0xab" : "+r"(op) : "r"(arg) : "memory");
    for (;;) {
        /* Not reached under QEMU; a debugger-less part stops here. */
    }
}

void HardFault_Handler(void)
{
    semihosting_exit(EXIT_HARD_FAULT);
}

/* Every other exception or interrupt: none is expected. */
void Default_Handler(void)
{
    semihosting_exit(EXIT_EXCEPTION);
}

/* ---- The heap -------------------------------------------------------------------------------- */

/* newlib's malloc (which fopen and the stdio buffers use) grows its pool with _sbrk. This one
 * hands out the linker script's 16 KiB heap region and fails past its end; it replaces
 * librdimon's weak _sbrk, which grows from `end` up to the stack pointer and so would refuse
 * any memory here (the stack sits below the statics, at the bottom of RAM). */
void *_sbrk(ptrdiff_t increment)
{
    static uint8_t *brk = _heap_start;
    uint8_t *old = brk;

    if (increment > _heap_end - brk || increment < _heap_start - brk) {
        errno = ENOMEM;
        return (void *)-1;
    }
    brk += increment;
    return old;
}

/* ---- The stack's high-water mark ------------------------------------------------------------ */

/* Bytes of stack used at the deepest so far: from the top of the stack down to the lowest
 * word that no longer holds the paint (the way the Rust firmware's cortex-m-stack counts). */
size_t board_stack_high_water(void)
{
    const uint32_t *p = _stack_end;
    while (p < _stack_start && *p == STACK_PAINT) {
        p++;
    }
    return (size_t)((const uint8_t *)_stack_start - (const uint8_t *)p);
}
