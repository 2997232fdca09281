/*
 * Counts the guest instructions QEMU executes: a TCG plugin (API version 1, QEMU 7.2+).
 *
 *   -plugin libo3n-icount.so,outfile=PATH[,NAME=ADDR]...
 *
 * Every translated block adds its instruction count to one counter when it starts executing
 * (an inline add, no callback per instruction), so a block left early by an exception counts
 * in full: an overcount of a few instructions per exception, and the firmware takes none on
 * its way. Every option but `outfile` is a marker, NAME=ADDR (at most 8; NAME up to 31
 * characters, not `total` or `error`): the entry address of a function. The counter is read
 * each time a marker is entered (a marker's entry starts a block, since the call that reaches
 * it ends one, so the reading is exact to the block). At exit PATH receives
 *
 *   total=N
 *   NAME=N       (one line per entry of a marker, in the order they happened)
 *   error=...    (only if the hits could not all be recorded)
 *
 * The firmware's markers (firmware-sim/src/firmware/profile.rs) are `begin` and `end` around
 * the pass, and `block` and `seen` around each block output the pass hands its observer.
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "qemu-plugin-v1.h"

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

#define MAX_MARKS 8

static uint64_t insns;
static char outfile[4096];

static struct {
    char name[32];
    uint64_t pc;
} marks[MAX_MARKS];
static size_t n_marks;

/* Every marker entry so far: which marker, and the counter then. */
static struct hit {
    size_t mark;
    uint64_t insns;
} *hits;
static size_t n_hits, cap_hits;
static int out_of_memory;

static void on_mark(unsigned int vcpu, void *userdata)
{
    (void)vcpu;
    if (n_hits == cap_hits) {
        size_t cap = cap_hits ? 2 * cap_hits : 256;
        struct hit *h = realloc(hits, cap * sizeof *h);
        if (h == NULL) {
            out_of_memory = 1;
            return;
        }
        hits = h;
        cap_hits = cap;
    }
    hits[n_hits].mark = (size_t)(uintptr_t)userdata;
    hits[n_hits].insns = insns;
    n_hits++;
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &insns, n);
    for (size_t i = 0; i < n; i++) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        uint64_t pc = qemu_plugin_insn_vaddr(insn);
        for (size_t m = 0; m < n_marks; m++) {
            if (pc == marks[m].pc) {
                qemu_plugin_register_vcpu_insn_exec_cb(insn, on_mark, QEMU_PLUGIN_CB_NO_REGS,
                                                       (void *)(uintptr_t)m);
            }
        }
    }
}

static void write_counts(qemu_plugin_id_t id, void *userdata)
{
    (void)id;
    (void)userdata;
    FILE *f = fopen(outfile, "w");
    if (f == NULL) {
        perror(outfile);
        return;
    }
    fprintf(f, "total=%" PRIu64 "\n", insns);
    for (size_t i = 0; i < n_hits; i++) {
        fprintf(f, "%s=%" PRIu64 "\n", marks[hits[i].mark].name, hits[i].insns);
    }
    if (out_of_memory) {
        /* A line the reader cannot take for a marker: the hits above are incomplete. */
        fprintf(f, "error=out of memory\n");
    }
    fclose(f);
}

static int parse_addr(const char *s, uint64_t *out)
{
    char *end = NULL;
    unsigned long long v = strtoull(s, &end, 0);
    if (end == s || *end != '\0') {
        return -1;
    }
    *out = (uint64_t)v;
    return 0;
}

/* Whether the `len` bytes at `a` are `word`. */
static int is(const char *a, size_t len, const char *word)
{
    return strlen(word) == len && strncmp(a, word, len) == 0;
}

/* `NAME=ADDR` as marker n_marks; -1 when malformed, a duplicate, a name the output file uses
 * for itself, or one too many. */
static int add_mark(const char *a)
{
    const char *eq = strchr(a, '=');
    size_t len = eq ? (size_t)(eq - a) : 0;
    if (len == 0 || len >= sizeof marks[0].name || n_marks == MAX_MARKS) {
        return -1;
    }
    if (is(a, len, "total") || is(a, len, "error") || is(a, len, "outfile")) {
        return -1;
    }
    uint64_t pc;
    if (parse_addr(eq + 1, &pc) != 0) {
        return -1;
    }
    for (size_t m = 0; m < n_marks; m++) {
        if (is(a, len, marks[m].name)) {
            return -1;
        }
    }
    memcpy(marks[n_marks].name, a, len);
    marks[n_marks].name[len] = '\0';
    marks[n_marks].pc = pc;
    n_marks++;
    return 0;
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv)
{
    (void)info;
    for (int i = 0; i < argc; i++) {
        const char *a = argv[i];
        if (strncmp(a, "outfile=", 8) == 0 && strlen(a + 8) < sizeof outfile) {
            strcpy(outfile, a + 8);
        } else if (add_mark(a) != 0) {
            fprintf(stderr, "o3n-icount: bad argument '%s'\n", a);
            return -1;
        }
    }
    if (outfile[0] == '\0') {
        fprintf(stderr, "o3n-icount: outfile=PATH is required\n");
        return -1;
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, write_counts, NULL);
    return 0;
}
