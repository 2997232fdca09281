/*
 * main.c: the golden cases through the O3N C API (o3n.h), as a firmware would run them.
 *
 * For each golden case (blobs.c's table, compiled in from the blob folder) the program opens
 * the case's calibration and vocabulary, reads the case's frame from the file <name>.rgb
 * straight into the arena's frame slot (as a camera driver would write it), runs the int8
 * pass in the arena and prints the SHA-256 of the labels and of the occupancy logits, which
 * it hashes in the per-block callback. On the host it also runs o3n_run with its own buffers
 * and the f32 pass. Then it makes the calls that must fail and prints their status.
 *
 * Every line it prints has a fixed form that a Rust test parses (see the printf calls):
 *   o3n-c-version, o3n-c-selftest, o3n-c-result, o3n-c-run and o3n-c-f32 (host),
 *   o3n-c-stack (boards: the stack high-water mark of the good path), o3n-c-status,
 *   o3n-c-error (an unexpected failure), and last o3n-c-done.
 * main returns 0 when nothing failed unexpectedly, else 2.
 *
 * Memory: the arena (O3N_ARENA_BYTES_SMALL_VOCAB, 16-byte aligned: the golden cases' five and
 * six entries need no more) and the handles are statics; on the boards there is no buffer
 * besides them (the frame goes into the arena, the labels come back inside it; two calls meant
 * to fail borrow a labels buffer from the stack), and the blobs stay in flash. The boards'
 * linker scripts put the arena alone in a 512 KiB region and everything else, the stack
 * included, in a 128 KiB one (boards/an500.ld, boards/an547.ld).
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "blobs.h"
#include "o3n.h"
#include "sha256.h"

/* The arena of every pass: scratch memory the library plans its tensors in. 16-byte alignment
 * is what the library prefers (4 is the least it accepts). Sized for vocabularies of up to
 * O3N_SMALL_VOCAB_ENTRIES (6) entries, which fits the 512 KiB region (a longer vocabulary would
 * get O3N_STATUS_ARENA_TOO_SMALL; O3N_ARENA_BYTES fits all). The host build uses the same
 * arena, so that it runs exactly what the boards run. On the boards the arena is in its own
 * section, .bss.o3n_arena (no-bits, as any .bss.*), which boards/common.ld places in the arena
 * region. */
#ifdef O3N_HOST
#define ARENA_SECTION
#else
#define ARENA_SECTION __attribute__((section(".bss.o3n_arena")))
#endif
static uint8_t arena[O3N_ARENA_BYTES_SMALL_VOCAB] __attribute__((aligned(16))) ARENA_SECTION;

/* The open handles (static: a handle is 6 KB for a model on a 32-bit part). They borrow the
 * blobs, which stay in flash. */
static O3nModel model;
static O3nCalibration calibration;
static O3nVocab vocab;

/* Handles for the calls that are meant to fail, so that those leave the good ones open. */
static O3nModel model2;
static O3nCalibration calibration2;
static O3nVocab vocab2;

/* Bytes for a model handle 4 bytes off its required 8-byte alignment. */
static uint8_t misaligned_handle[sizeof(O3nModel) + 8] __attribute__((aligned(8)));

/* Unexpected failures on the good path. */
static int failures;

/* ---- Helpers ------------------------------------------------------------------------------ */

/* Prints an unexpected failure of `call` for case `case_name` and counts it. */
static void fail(const char *case_name, const char *call, int status, const char *message)
{
    printf("o3n-c-error case=%s call=%s status=%d message=%s\n", case_name, call, status, message);
    failures++;
}

/* Checks a call of the good path: 1 when it succeeded, else prints and counts it, 0. */
static int check(const char *case_name, const char *call, O3nStatus status)
{
    if (status == O3N_STATUS_OK) {
        return 1;
    }
    fail(case_name, call, (int)status, o3n_status_message(status));
    return 0;
}

/* The 64 hex digits of a finished hash. */
static void finish_hex(Sha256 *s, char hex[2 * SHA256_DIGEST_BYTES + 1])
{
    uint8_t digest[SHA256_DIGEST_BYTES];
    sha256_final(s, digest);
    sha256_hex(digest, hex);
}

/* The 64 hex digits of the SHA-256 of a buffer. */
static void buffer_hex(const void *data, size_t len, char hex[2 * SHA256_DIGEST_BYTES + 1])
{
    Sha256 s;
    sha256_init(&s);
    sha256_update(&s, data, len);
    finish_hex(&s, hex);
}

/* Reads the frame of case `case_name` (the file <name>.rgb in the working directory: exactly
 * O3N_IMAGE_BYTES of RGB888) into `dst`, as a camera driver would deliver it. Returns 1 when
 * the file holds exactly one frame. On the boards newlib's semihosting opens the file on the
 * host, relative to QEMU's working directory. */
static int read_frame(const char *case_name, uint8_t *dst)
{
    char path[96];
    FILE *f;
    size_t got;
    int extra;

    if (snprintf(path, sizeof path, "%s.rgb", case_name) >= (int)sizeof path) {
        fail(case_name, "read_frame", -1, "case name too long");
        return 0;
    }
    f = fopen(path, "rb");
    if (f == NULL) {
        fail(case_name, "read_frame", -1, "cannot open the frame file");
        return 0;
    }
    got = fread(dst, 1, O3N_IMAGE_BYTES, f);
    extra = fgetc(f); /* EOF when the file ends with the frame */
    fclose(f);
    if (got != O3N_IMAGE_BYTES || extra != EOF) {
        fail(case_name, "read_frame", -1, "the frame file is not O3N_IMAGE_BYTES long");
        return 0;
    }
    return 1;
}

/* ---- The per-block callbacks -------------------------------------------------------------- */

/* What hash_logits hashes into (O3nRunOptions.user). */
typedef struct LogitsHash {
    Sha256 sha;
    int seen; /* times the logits block was reported: 1 after a whole pass */
} LogitsHash;

/* Hashes the occupancy logits (block O3N_BLOCK_OCCUPANCY_LOGITS: `len` int8 elements) as the
 * pass reports them; the data is valid only during the call. Returns 0: go on. */
static int32_t hash_logits(void *user, const O3nBlock *block)
{
    LogitsHash *h = (LogitsHash *)user;
    if (block->id == O3N_BLOCK_OCCUPANCY_LOGITS && block->dtype == O3N_DTYPE_I8) {
        sha256_update(&h->sha, block->data, block->len);
        h->seen++;
    }
    return 0;
}

/* Stops the pass after block 3 (a non-zero return): the pass returns O3N_STATUS_STOPPED. */
static int32_t stop_after_block_3(void *user, const O3nBlock *block)
{
    (void)user;
    return block->id == 3 ? 1 : 0;
}

/* ---- The board path: the frame in the arena, o3n_run_in_arena ----------------------------- */

/* Opens a case's calibration and vocabulary into the good handles. */
static int open_case(const GoldenCase *c)
{
    return check(c->name, "calibration_open",
                 o3n_calibration_open(&calibration, c->calibration.start,
                                      blob_len(&c->calibration))) &&
           check(c->name, "vocab_open",
                 o3n_vocab_open(&vocab, c->vocab.start, blob_len(&c->vocab)));
}

/* Runs one case as a firmware does and prints its o3n-c-result line. */
static void run_case(const GoldenCase *c)
{
    uint8_t *slot = NULL;
    const uint8_t *labels = NULL;
    O3nRunReport report;
    O3nRunOptions options;
    LogitsHash logits;
    char labels_hex[2 * SHA256_DIGEST_BYTES + 1];
    char logits_hex[2 * SHA256_DIGEST_BYTES + 1];

    if (!open_case(c)) {
        return;
    }
    /* 1. Where the frame goes: the slot's place depends on the vocabulary's length. */
    if (!check(c->name, "frame_slot", o3n_frame_slot(&vocab, arena, sizeof arena, &slot))) {
        return;
    }
    /* 2. The "camera" writes the frame into the slot. */
    if (!read_frame(c->name, slot)) {
        return;
    }
    /* 3. The pass, with the logits hashed block by block and the report filled in. */
    sha256_init(&logits.sha);
    logits.seen = 0;
    memset(&options, 0, sizeof options);
    memset(&report, 0, sizeof report);
    options.on_block = hash_logits;
    options.user = &logits;
    options.report = &report;
    if (!check(c->name, "run_in_arena",
               o3n_run_in_arena(&model, &calibration, &vocab, arena, sizeof arena, &labels,
                                &options))) {
        return;
    }
    if (logits.seen != 1) {
        fail(c->name, "run_in_arena", -1, "the logits block was not reported once");
        return;
    }
    /* 4. The labels lie in the arena until its next use. */
    buffer_hex(labels, O3N_LABELS_BYTES, labels_hex);
    finish_hex(&logits.sha, logits_hex);
    printf("o3n-c-result case=%s labels_sha256=%s logits_sha256=%s arena_bytes=%lu blocks=%lu\n",
           c->name, labels_hex, logits_hex, (unsigned long)report.arena_bytes,
           (unsigned long)report.blocks);
}

/* ---- The host's extra checks: o3n_run with separate buffers, the f32 pass ----------------- */

#ifdef O3N_HOST
static O3nModelF32 model_f32;
static O3nVocab vocab_f32;

static void host_runs(void)
{
    uint8_t *image = (uint8_t *)malloc(O3N_IMAGE_BYTES);
    uint8_t *labels = (uint8_t *)malloc(O3N_LABELS_BYTES);
    int8_t *logits = (int8_t *)malloc(O3N_LOGITS_LEN);
    /* The f32 arena, 16-byte aligned by hand (C99 has no aligned_alloc). */
    uint8_t *arena_f32_alloc = (uint8_t *)malloc(O3N_ARENA_BYTES_F32 + 15);
    uint8_t *arena_f32 =
        (uint8_t *)(((uintptr_t)arena_f32_alloc + 15) & ~(uintptr_t)15);
    int f32_open;
    size_t i;

    if (image == NULL || labels == NULL || logits == NULL || arena_f32_alloc == NULL) {
        fail("-", "malloc", -1, "out of memory");
        goto done;
    }
    f32_open = check("-", "model_f32_open",
                     o3n_model_f32_open(&model_f32, blob_model_f32.start,
                                        blob_len(&blob_model_f32)));

    for (i = 0; i < GOLDEN_CASE_COUNT; i++) {
        const GoldenCase *c = &golden_cases[i];
        O3nRunOptions options;
        char labels_hex[2 * SHA256_DIGEST_BYTES + 1];
        char logits_hex[2 * SHA256_DIGEST_BYTES + 1];

        if (!open_case(c) || !read_frame(c->name, image)) {
            continue;
        }
        /* o3n_run: the image, the labels and the logits in the caller's own buffers. */
        memset(&options, 0, sizeof options);
        options.logits = logits;
        options.logits_len = O3N_LOGITS_LEN;
        if (check(c->name, "run",
                  o3n_run(&model, &calibration, &vocab, image, O3N_IMAGE_BYTES, arena,
                          sizeof arena, labels, O3N_LABELS_BYTES, &options))) {
            buffer_hex(labels, O3N_LABELS_BYTES, labels_hex);
            buffer_hex(logits, O3N_LOGITS_LEN, logits_hex);
            printf("o3n-c-run case=%s labels_sha256=%s logits_sha256=%s\n", c->name, labels_hex,
                   logits_hex);
        }
        /* The f32 pass: the f32 model and the case's vocabulary compiled for it. */
        if (f32_open &&
            check(c->name, "vocab_f32_open",
                  o3n_vocab_open(&vocab_f32, c->vocab_f32.start, blob_len(&c->vocab_f32))) &&
            check(c->name, "run_f32",
                  o3n_run_f32(&model_f32, &calibration, &vocab_f32, image, O3N_IMAGE_BYTES,
                              arena_f32, O3N_ARENA_BYTES_F32, labels, O3N_LABELS_BYTES, NULL))) {
            buffer_hex(labels, O3N_LABELS_BYTES, labels_hex);
            printf("o3n-c-f32 case=%s labels_sha256=%s\n", c->name, labels_hex);
        }
    }
done:
    free(image);
    free(labels);
    free(logits);
    free(arena_f32_alloc);
}
#endif

/* ---- The calls that must fail ------------------------------------------------------------- */

/* Prints the status of a call meant to fail (the Rust test knows which code each must give). */
static void status_line(const char *call, O3nStatus status)
{
    printf("o3n-c-status call=%s status=%d message=%s\n", call, (int)status,
           o3n_status_message(status));
}

/* o3n_run on `image` with `m`, the good calibration and vocabulary and the whole arena, for
 * the calls meant to fail. Its labels lie on the stack: the boards have no RAM for a labels
 * buffer besides the arena (the int8 pass needs all of it), and these calls fail before they
 * write anything. noinline: the 32 KiB of stack are taken only here and given back before
 * the next pass runs. */
static O3nStatus __attribute__((noinline)) run_with_stack_labels(const O3nModel *m,
                                                                 const uint8_t *image)
{
    uint8_t labels[O3N_LABELS_BYTES];
    return o3n_run(m, &calibration, &vocab, image, O3N_IMAGE_BYTES, arena, sizeof arena, labels,
                   sizeof labels, NULL);
}

static void bad_calls(void)
{
    const GoldenCase *c = &golden_cases[0];
    const size_t model_len = blob_len(&blob_model);
    uint32_t entries = 0;
    size_t need;
    uint8_t *slot = NULL, *other_slot = NULL;
    const uint8_t *labels = NULL;
    O3nRunOptions options;
    const char *name;

    /* The good handles: the first case's calibration and vocabulary, its frame slot. */
    if (!open_case(c) || !check(c->name, "vocab_entries", o3n_vocab_entries(&vocab, &entries)) ||
        !check(c->name, "frame_slot", o3n_frame_slot(&vocab, arena, sizeof arena, &slot))) {
        return;
    }
    need = o3n_arena_bytes(entries);
    if (need == 0) {
        fail(c->name, "arena_bytes", 0, "no arena size for the first case's vocabulary");
        return;
    }

    /* Null pointers. */
    status_line("model_open_null_handle", o3n_model_open(NULL, blob_model.start, model_len));
    status_line("model_open_null_blob", o3n_model_open(&model2, NULL, model_len));
    status_line("calibration_open_null_blob",
                o3n_calibration_open(&calibration2, NULL, blob_len(&c->calibration)));
    status_line("vocab_open_null_blob", o3n_vocab_open(&vocab2, NULL, blob_len(&c->vocab)));
    status_line("vocab_entries_null_out", o3n_vocab_entries(&vocab, NULL));
    status_line("frame_slot_null_slot", o3n_frame_slot(&vocab, arena, sizeof arena, NULL));
    status_line("run_in_arena_null_labels",
                o3n_run_in_arena(&model, &calibration, &vocab, arena, sizeof arena, NULL, NULL));
    /* The null model is reported before any buffer is looked at. */
    status_line("run_null_model", run_with_stack_labels(NULL, slot));
#ifdef O3N_HOST
    /* The f32 entry points (hosted targets only). */
    status_line("model_f32_open_null_blob",
                o3n_model_f32_open(&model_f32, NULL, blob_len(&blob_model_f32)));
    status_line("run_f32_null_model",
                o3n_run_f32(NULL, &calibration, &vocab, slot, O3N_IMAGE_BYTES, arena,
                            sizeof arena, slot, O3N_LABELS_BYTES, NULL));
#endif

    /* An arena one byte short of the vocabulary's need. */
    status_line("run_in_arena_short_arena",
                o3n_run_in_arena(&model, &calibration, &vocab, arena, need - 1, &labels, NULL));
    status_line("frame_slot_short_arena", o3n_frame_slot(&vocab, arena, need - 1, &other_slot));

    /* Truncated model blobs; the handle whose open failed is not open. */
    status_line("model_open_truncated_100", o3n_model_open(&model2, blob_model.start, 100));
    status_line("model_open_truncated_half",
                o3n_model_open(&model2, blob_model.start, model_len / 2));
    status_line("run_unopened_model",
                o3n_run_in_arena(&model2, &calibration, &vocab, arena, sizeof arena, &labels,
                                 NULL));

    /* A handle pointer off its alignment (O3N_HANDLE_ALIGN). */
    status_line("model_open_misaligned_handle",
                o3n_model_open((O3nModel *)(void *)(misaligned_handle + 4), blob_model.start,
                               model_len));

    /* A vocabulary compiled for another model opens (it is a valid blob) but cannot run. */
    status_line("vocab_open_other_model",
                o3n_vocab_open(&vocab2, blob_other_vocab.start, blob_len(&blob_other_vocab)));
    status_line("run_in_arena_other_model_vocab",
                o3n_run_in_arena(&model, &calibration, &vocab2, arena, sizeof arena, &labels,
                                 NULL));

    /* The image inside the arena the pass writes: o3n_run refuses (o3n_run_in_arena is the
     * call for a frame in the slot). */
    status_line("run_image_in_arena", run_with_stack_labels(&model, slot));

    /* A callback that stops the pass. */
    memset(&options, 0, sizeof options);
    options.on_block = stop_after_block_3;
    status_line("run_in_arena_stopped",
                o3n_run_in_arena(&model, &calibration, &vocab, arena, sizeof arena, &labels,
                                 &options));

    /* No block past the last. */
    name = o3n_block_name(O3N_BLOCK_COUNT);
    printf("o3n-c-status call=block_name_past_end status=0 message=%s\n",
           name != NULL ? name : "(null)");
}

/* ---- main --------------------------------------------------------------------------------- */

int main(void)
{
    size_t i;

    printf("o3n-c-version %s\n", o3n_version());
    /* Every hash below relies on the SHA-256 code: check it first (a failure counts). */
    if (sha256_selftest()) {
        printf("o3n-c-selftest sha256=ok\n");
    } else {
        printf("o3n-c-selftest sha256=FAILED\n");
        failures++;
    }

    /* The model: opened (validated) once, used by every case. */
    check("-", "model_open", o3n_model_open(&model, blob_model.start, blob_len(&blob_model)));

    for (i = 0; i < GOLDEN_CASE_COUNT; i++) {
        run_case(&golden_cases[i]);
    }
#ifdef O3N_HOST
    host_runs();
#else
    {
        /* The stack the good path used at its deepest (the cases' passes), from the painted
         * stack (boards/startup.c). */
        extern size_t board_stack_high_water(void);
        printf("o3n-c-stack bytes=%lu\n", (unsigned long)board_stack_high_water());
    }
#endif
    bad_calls();

    printf("o3n-c-done cases=%d failures=%d\n", GOLDEN_CASE_COUNT, failures);
    /* newlib buffers stdout: the last lines must reach the console before exit. */
    fflush(stdout);
    return failures == 0 ? 0 : 2;
}
