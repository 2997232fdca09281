/* QEMU's mps3-an547 (Cortex-M55, SSE-300). The CPU boots from the 512 KiB ITCM at 0x0, which
 * holds the vectors, the code and the small constants; the blobs (weights, vocabularies,
 * calibrations) live in the 8 MiB QSPI flash at 0x2800_0000. RAM is split as on the M7 board
 * (an STM32H743's DTCM and AXI SRAM), in the SRAM at 0x2100_0000: a 128 KiB region for the
 * stack and every static but the arena, and right after it a 512 KiB region for the arena
 * alone; the linker fails when either overflows. The CPU runs in the Secure state with the SAU
 * off, so every address is Secure and the Non-secure aliases below are usable as they are. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 512K
  BLOBS : ORIGIN = 0x28000000, LENGTH = 8M
  /* The stack at the bottom of the first region; an overflow also trips MSPLIM (cortex-m-rt's
   * set-msplim). */
  STACK : ORIGIN = 0x21000000, LENGTH = 64K
  RAM   : ORIGIN = 0x21010000, LENGTH = 64K
  ARENA : ORIGIN = 0x21020000, LENGTH = 512K
}

INCLUDE common.x
INCLUDE arena.x
