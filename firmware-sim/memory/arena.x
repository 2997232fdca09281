/* The product's arena region (included by an500.x and an547.x, not by the malformed-corpus
 * runner's maps): the static named O3N_ARENA (src/firmware/mod.rs) alone in region ARENA. */

/* cortex-m-rt's zero-init-ram zeroes _ram_start .. _ram_end at reset (instead of .bss alone):
 * here the statics' region and the arena's, which each board puts back to back, so the arena
 * (whose ConstStaticCell flag must start clear) is zeroed like any .bss. */
_ram_start = ORIGIN(RAM);
_ram_end = ORIGIN(ARENA) + LENGTH(ARENA);
ASSERT(ORIGIN(RAM) + LENGTH(RAM) == ORIGIN(ARENA), "the statics' and the arena's regions must be back to back (one zeroing loop)");

SECTIONS
{
  /* The arena: the static named O3N_ARENA (src/firmware/mod.rs), alone in its region; zeroed
   * at reset with the statics (above). */
  .o3n_arena (NOLOAD) : ALIGN(16)
  {
    *(.bss.*O3N_ARENA*);
  } > ARENA
} INSERT BEFORE .bss;

