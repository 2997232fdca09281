/* an547.ld: the golden example on QEMU's mps3-an547 (Cortex-M55, SSE-300), the memory map of
 * the Rust firmware (firmware-sim/memory/an547.x). The CPU boots from the 512 KiB ITCM at
 * 0x0, which holds the vectors, the code and the small constants; the blobs (model,
 * vocabularies, calibrations) live in the 8 MiB QSPI flash at 0x2800_0000. RAM is split as on
 * the M7 board (an STM32H743's DTCM and AXI SRAM), in the SRAM at 0x2100_0000: a 128 KiB
 * region for the stack and every static but the arena (the heap among them), and right after
 * it a 512 KiB region for the arena alone; the link fails when either overflows. The CPU runs
 * in the Secure state with the SAU off, so every address is usable as it is. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 512K
  BLOBS (r)   : ORIGIN = 0x28000000, LENGTH = 8M
  /* The stack at the bottom of the first region; an overflow also trips MSPLIM (startup.c
   * sets it). */
  STACK (rw)  : ORIGIN = 0x21000000, LENGTH = 64K
  RAM (rw)    : ORIGIN = 0x21010000, LENGTH = 64K
  /* The arena (main.c's `arena`, section .bss.o3n_arena). */
  ARENA (rw)  : ORIGIN = 0x21020000, LENGTH = 512K
}

INCLUDE common.ld
