/* Shared by both boards' memory.x (included by cortex-m-rt's link.x). */

_stack_end = ORIGIN(STACK);
_stack_start = ORIGIN(STACK) + LENGTH(STACK);

/* No exception loops forever (cortex-m-rt's defaults do): HardFault goes to the safe handler
 * src/firmware/mod.rs defines as `UsageFault` (a handler named HardFault would have to be an
 * `unsafe fn`), every other exception to the one it defines as `SVCall`; each exits QEMU with
 * its own code. */
HardFault = UsageFault;
DefaultHandler = SVCall;

/* The blobs: every static whose name holds O3N_BLOB (build.rs names them so), ahead of .rodata
 * so that its pattern claims them first. */
SECTIONS
{
  .o3n_blobs : ALIGN(16)
  {
    KEEP(*(.rodata.*O3N_BLOB*));
    . = ALIGN(16);
  } > BLOBS
} INSERT BEFORE .rodata;
