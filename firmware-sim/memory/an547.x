/* QEMU's mps3-an547 (Cortex-M55, SSE-300). The CPU boots from the 512 KiB ITCM at 0x0, which
 * holds the vectors, the code and the small constants; the blobs (weights, vocabularies,
 * calibrations) live in the 8 MiB QSPI flash at 0x2800_0000. RAM is 1 MiB of the SRAM at
 * 0x2100_0000 (the 512 KiB DTCM is too small for the arena): the arena, every static and the
 * stack together. The CPU runs in the Secure state with the SAU off, so every address is
 * Secure and the Non-secure aliases below are usable as they are. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 512K
  BLOBS : ORIGIN = 0x28000000, LENGTH = 8M
  /* The stack at the bottom of RAM; an overflow also trips MSPLIM (cortex-m-rt's set-msplim). */
  STACK : ORIGIN = 0x21000000, LENGTH = 64K
  RAM   : ORIGIN = 0x21010000, LENGTH = 1M - 64K
}

INCLUDE common.x
