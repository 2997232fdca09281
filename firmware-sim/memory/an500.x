/* QEMU's mps2-an500 (Cortex-M7), laid out as an STM32H743: the 4 MiB SSRAM at 0x0 stands for
 * the part's flash (code, constants and the blobs); of the SSRAM at 0x2000_0000 we use two
 * regions as the part's two: a 128 KiB "DTCM" (the stack and every static but the arena) and,
 * right after it, a 512 KiB "AXI SRAM" that holds the arena alone. The linker fails when
 * either overflows. (On the real part the two are not adjacent; here they are, so one zeroing
 * loop at reset covers both: common.x.) */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  /* The DTCM: the stack's 64 KiB at its bottom (an overflow runs off the start of RAM into
   * unmapped space and faults, instead of silently overwriting statics: flip-link's layout),
   * the statics above it. */
  STACK : ORIGIN = 0x20000000, LENGTH = 64K
  RAM   : ORIGIN = 0x20010000, LENGTH = 64K
  /* The AXI SRAM: the arena. */
  ARENA : ORIGIN = 0x20020000, LENGTH = 512K
}

/* The blobs share the flash with the code here (the M55 board keeps them apart). */
REGION_ALIAS("BLOBS", FLASH);

INCLUDE common.x
INCLUDE arena.x
